"""The place database at scale: exact (flat) vs IVF-Flat vs IVF-PQ with exact re-ranking vs HNSW, side by side.

    python benchmarks/place_db.py [--n 1000000] [--dim 640] [--queries 1000] [--nlist 1024] [--nprobe 16 32]
        [--pq-m 64] [--rerank 100 400] [--hnsw-m 32] [--ef-search 64 128] [--hnsw-budget-s 600] [--threads 2]

Data (synthetic, clustered, so that recall means something): ``n / 1000`` areas (random centres, std 1 per
dimension), ``n / 10`` places in them (offsets of std ``--place-spread``), and ``n`` database views of the places
(noise of std ``--view-noise``), each L2-normalised like a BEV²PR descriptor; the queries are new views of random
places. The descriptors are generated in chunks into a memory-mapped ``.npy`` in a temporary folder (removed at the
end) and every database reads them from there, so memory stays far below the data size plus one index.

Measured for each index type, through :class:`bev2pr.place.PlaceDatabase` (its ``search`` is what ``bev2pr
query`` runs): build time (training + adding), save time, size on disk, the process's RSS after the queries
(memory-mapped pages it touched included), query latency p50 / p99 at batch 1 and per batch of 256 (the database
loaded back memory-mapped), place recall R@1 / R@10 (a query is right when one of its top k is a view of its own
place: the known ground truth) and NN@1 / NN@10 (the share of the exact search's top 1 / top 10 it returns: recall
relative to exact search, computed with ``faiss.knn``). HNSW is built only when an estimate from a partial build
says it fits ``--hnsw-budget-s``; otherwise the table says so. faiss runs ``--threads`` threads.
"""
from __future__ import annotations

import gc
import math
import resource
import shutil
import tempfile
from pathlib import Path

import _common
import faiss
import numpy as np
from tqdm.auto import tqdm

from bev2pr.place import PlaceDatabase

CHUNK = 50_000


def rss_gb() -> float:
    """Resident set size of this process, GB (psutil if present, else the peak from getrusage)."""
    try:
        import psutil

        return psutil.Process().memory_info().rss / 1e9
    except ImportError:
        return peak_gb()


def peak_gb() -> float:
    """Peak resident set size of this process so far, GB (Linux reports KB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def normalise(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def generate(args, folder: Path):
    """The database views (a memory-mapped ``.npy``), their place of each row, the queries and their places."""
    rng = np.random.default_rng(args.seed)
    n, d = args.n, args.dim
    n_areas, n_places = max(1, n // 1000), max(1, n // 10)
    areas = rng.standard_normal((n_areas, d)).astype(np.float32)
    places = areas[rng.integers(0, n_areas, n_places)] + args.place_spread * rng.standard_normal(
        (n_places, d)).astype(np.float32)
    place_of_row = rng.integers(0, n_places, n).astype(np.int64)
    path = folder / "descriptors.npy"
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(n, d))
    for start in tqdm(range(0, n, CHUNK), desc="generating descriptors", unit="chunk"):
        stop = min(n, start + CHUNK)
        noise = np.random.default_rng([args.seed, start]).standard_normal((stop - start, d)).astype(np.float32)
        out[start:stop] = normalise(places[place_of_row[start:stop]] + args.view_noise * noise)
    out.flush()
    del out
    query_place = rng.choice(np.unique(place_of_row), size=args.queries, replace=False)
    noise = rng.standard_normal((args.queries, d)).astype(np.float32)
    queries = normalise(places[query_place] + args.view_noise * noise)
    return np.load(path, mmap_mode="r"), place_of_row, queries, query_place


def scores(ids: np.ndarray, exact: np.ndarray, place_of_row: np.ndarray, query_place: np.ndarray) -> dict:
    """Place recall R@1/R@10, and NN@1/NN@10 against the exact top 1 / top 10, in percent."""
    hit = place_of_row[np.maximum(ids, 0)] == query_place[:, None]
    hit &= ids >= 0
    nn10 = np.mean([len(set(a[:10]) & set(b[:10])) / 10 for a, b in zip(ids, exact)])
    return {"R@1": 100 * hit[:, 0].mean(), "R@10": 100 * hit[:, :10].any(1).mean(),
            "NN@1": 100 * (ids[:, 0] == exact[:, 0]).mean(), "NN@10": 100 * nn10}


def latency(db: PlaceDatabase, queries: np.ndarray, batch: int, count: int, repeats: int, desc: str, **kw):
    """Per-call times (ms) of ``count`` batch-1 searches, or of every batch of ``batch`` (``repeats`` passes), and
    the ids of the last pass."""
    times, found = [], []
    db.search(queries[:batch], 10, **kw)  # warm: first touch of the memory maps
    if batch == 1:
        for i in tqdm(range(count), desc=desc, unit="query", leave=False):
            times.append(1000 * _common.timed(lambda i=i: db.search(queries[i:i + 1], 10, **kw), warmup=0, repeats=1))
        return np.array(times), None
    for _ in tqdm(range(repeats), desc=desc, unit="pass", leave=False):
        found = []
        for start in range(0, len(queries), batch):
            ids, seconds = _common.timed_result(
                lambda start=start: db.search(queries[start:start + batch], 10, **kw).ids)
            found.append(ids)
            times.append(1000 * seconds)
    return np.array(times), np.concatenate(found)


def estimate_hnsw(x: np.ndarray, m: int, probe: int) -> tuple[float, float]:
    """Seconds to build HNSW on ``probe`` rows, and the estimate for all rows (insertion cost grows with log n)."""
    probe = min(probe, len(x))
    index = faiss.IndexHNSWFlat(x.shape[1], m)

    def partial_build() -> None:
        for start in tqdm(range(0, probe, 10_000), desc=f"hnsw{m}: partial build to estimate", unit="chunk"):
            index.add(np.ascontiguousarray(x[start:min(probe, start + 10_000)]))

    spent = _common.timed(partial_build, warmup=0, repeats=1)
    return spent, spent * (len(x) / probe) * math.log(len(x)) / math.log(max(probe, 2))


def run(spec: str, settings: list[dict], x, tokens, queries, exact, place_of_row, query_place, folder: Path,
        args) -> list[dict]:
    """Build, save and load back one database; then time and score each search setting on it (one row each)."""
    db_dir = folder / spec.replace(",", "_")
    gc.collect()
    first = settings[0]

    def create() -> PlaceDatabase:
        db = PlaceDatabase.create(db_dir, args.dim, spec, train_size=args.train_size, **first)
        db.add(x, tokens, progress=True)
        db.build_index(progress=True)
        return db

    db, build = _common.timed_result(create)
    save = _common.timed(lambda db=db: db.save(progress=True), warmup=0, repeats=1)
    disk = sum(p.stat().st_size for p in db_dir.iterdir()) / 1e9
    del db
    gc.collect()
    db = PlaceDatabase.load(db_dir, mmap=True)
    flat = spec == "flat"
    rows = []
    for k, kw in enumerate(settings):
        name = " ".join([spec] + [f"{key.replace('_', '')} {v}" for key, v in kw.items()])
        b1, _ = latency(db, queries, 1, min(len(queries), args.flat_latency_queries if flat else args.latency_queries),
                        1, f"{name}: batch 1", **kw)
        b256, ids = latency(db, queries, 256, 0, 1 if flat else args.batch_repeats, f"{name}: batch 256", **kw)
        rows.append({"method": name, "build": build if k == 0 else None, "save": save if k == 0 else None,
                     "disk": disk if k == 0 else None, "rss": rss_gb(),
                     "b1_p50": np.percentile(b1, 50), "b1_p99": np.percentile(b1, 99), "b1_n": len(b1),
                     "b256_p50": np.percentile(b256, 50), "b256_p99": np.percentile(b256, 99), "b256_n": len(b256),
                     **scores(ids, exact, place_of_row, query_place)})
    del db
    gc.collect()
    shutil.rmtree(db_dir)
    return rows


def main() -> None:
    ap = _common.argument_parser(__doc__)
    ap.add_argument("--n", type=int, default=1_000_000, help="database descriptors")
    _common.add_common_arguments(ap, "dim")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--place-spread", type=float, default=0.3, help="std of a place around its area's centre")
    ap.add_argument("--view-noise", type=float, default=0.9, help="std of a view around its place")
    ap.add_argument("--nlist", type=int, default=1024, help="IVF lists")
    ap.add_argument("--nprobe", type=int, nargs="+", default=[16, 32], help="IVF lists visited per query (each "
                                                                             "value a row, same index)")
    ap.add_argument("--pq-m", type=int, default=64, help="PQ sub-quantizers (must divide --dim)")
    ap.add_argument("--rerank", type=int, nargs="+", default=[100, 400], help="IVF-PQ candidates re-ranked exactly "
                                                                              "(each value a row)")
    ap.add_argument("--train-size", type=int, default=None, help="IVF training sample (default 40·nlist)")
    ap.add_argument("--hnsw-m", type=int, default=32)
    ap.add_argument("--ef-search", type=int, nargs="+", default=[64, 128], help="HNSW search depth (each a row)")
    ap.add_argument("--hnsw-budget-s", type=float, default=600.0, help="skip HNSW when its build would take longer")
    ap.add_argument("--hnsw-probe", type=int, default=50_000, help="rows of the partial HNSW build that estimates it")
    ap.add_argument("--latency-queries", type=int, default=1000, help="batch-1 queries timed (approximate indexes)")
    ap.add_argument("--flat-latency-queries", type=int, default=20, help="batch-1 queries timed for flat")
    ap.add_argument("--batch-repeats", type=int, default=5, help="passes over the queries at batch 256 (flat: 1)")
    ap.add_argument("--methods", nargs="+", default=["flat", "ivf-flat", "ivf-pq", "hnsw"],
                    choices=["flat", "ivf-flat", "ivf-pq", "hnsw"])
    _common.add_common_arguments(ap, "threads", "seed")  # --threads: faiss's (this script never loads torch)
    ap.add_argument("--tmp", help="folder for the temporary data (default: the system's temporary folder)")
    args = _common.apply_common_arguments(ap.parse_args(), threads_for=("faiss",))
    folder = Path(tempfile.mkdtemp(prefix="bev2pr-place-db-", dir=args.tmp))
    rows, notes = [], []
    try:
        (x, place_of_row, queries, query_place), gen = _common.timed_result(lambda: generate(args, folder))
        (_, exact), t_exact = _common.timed_result(lambda: faiss.knn(queries, x, 10))  # NN@k's truth: exact search
        tokens = np.char.add(b"p", np.char.zfill(np.arange(args.n).astype("S"), 7))
        specs = {"flat": ("flat", [{}]),
                 "ivf-flat": (f"ivf{args.nlist},flat", [{"nprobe": n} for n in args.nprobe]),
                 "ivf-pq": (f"ivf{args.nlist},pq{args.pq_m}",
                            [{"nprobe": n, "rerank": r} for n in args.nprobe for r in args.rerank]),
                 "hnsw": (f"hnsw{args.hnsw_m}", [{"ef_search": e} for e in args.ef_search])}
        for method in args.methods:
            spec, settings = specs[method]
            if method == "hnsw":
                spent, est = estimate_hnsw(x, args.hnsw_m, args.hnsw_probe)
                if est > args.hnsw_budget_s:
                    notes.append(f"hnsw{args.hnsw_m}: not built — {min(args.hnsw_probe, args.n):,} rows took "
                                 f"{spent:.0f} s, so {args.n:,} would take about {est / 60:.0f} min on {args.threads} "
                                 f"threads, over --hnsw-budget-s {args.hnsw_budget_s:.0f}")
                    continue
                notes.append(f"hnsw{args.hnsw_m}: estimated {est:.0f} s from a partial build, within the budget")
            rows += run(spec, settings, x, tokens, queries, exact, place_of_row, query_place, folder, args)
        peak = peak_gb()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(f"\n{args.n:,} × {args.dim}-d synthetic clustered descriptors ({max(1, args.n // 1000):,} areas, "
          f"{max(1, args.n // 10):,} places), {args.queries} queries, faiss {faiss.__version__} with {args.threads} "
          f"threads; generated in {gen:.0f} s; exact ground truth (faiss.knn, all queries at once) {t_exact:.1f} s")
    head = (f"{'method':<36}{'build s':>9}{'save s':>8}{'disk GB':>8}{'RSS GB':>8}{'b1 p50':>9}{'b1 p99':>9}"
            f"{'vs flat':>8}{'b256 p50':>10}{'b256 p99':>10}{'R@1':>7}{'R@10':>7}{'NN@1':>7}{'NN@10':>7}")
    print(head)
    print("-" * len(head))
    flat_b1 = next((r["b1_p50"] for r in rows if r["method"] == "flat"), None)
    for r in rows:
        ratio = f"{flat_b1 / r['b1_p50']:.0f}×" if flat_b1 else "-"
        built = [f"{r[c]:>{w}.{f}f}" if r[c] is not None else f"{'″':>{w}}" for c, w, f in
                 (("build", 9, 1), ("save", 8, 1), ("disk", 8, 2))]
        print(f"{r['method']:<36}{''.join(built)}{r['rss']:>8.2f}"
              f"{r['b1_p50']:>9.2f}{r['b1_p99']:>9.2f}{ratio:>8}{r['b256_p50']:>10.1f}{r['b256_p99']:>10.1f}"
              f"{r['R@1']:>7.1f}{r['R@10']:>7.1f}{r['NN@1']:>7.1f}{r['NN@10']:>7.1f}")
    print("latencies in ms (″: the index above; b1: per query, over "
          + ", ".join(f"{r['b1_n']}" for r in rows) + " queries; b256: per batch of 256, over "
          + ", ".join(f"{r['b256_n']}" for r in rows) + " batches); vs flat: flat's b1 p50 over the method's; "
          "R@k: a view of the query's own place in the top k (%); NN@k: share of the exact top k found (%)")
    for note in notes:
        print(note)
    print(f"peak RSS {peak:.2f} GB")
    exact_r10 = next((r["R@10"] for r in rows if r["method"] == "flat"), None)
    if exact_r10 is not None:
        for r in rows:
            if r["method"] != "flat":
                ok = r["b1_p50"] < 5 and r["R@10"] >= exact_r10 - 1
                print(f"target (batch-1 p50 < 5 ms, R@10 within 1 point of exact {exact_r10:.1f}): {r['method']}: "
                      f"{r['b1_p50']:.2f} ms, R@10 {r['R@10']:.1f} — {'met' if ok else 'not met'}")


if __name__ == "__main__":
    main()
