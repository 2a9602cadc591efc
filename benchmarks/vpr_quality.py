"""Stage II quality on the default synthetic town: Conv-AP without and with BEV, against a floor and a ceiling.

    python benchmarks/vpr_quality.py --stage1 runs/bev_synthetic/version_0/checkpoints/last.ckpt
        [--dataroot data/synth --index data/synth-index] [--minutes 4] [--epochs N] [--seeds 0 1 2]
        [--val-fraction 0.25] [--lr 1e-4] [--new-lr 1e-3]
        [--bev-tap bottleneck|splat|decoder|map] [--structural-aggregator gem] [--structural-kwargs JSON]
        [--normalize-bev] [--bev-augment JSON] [--hard-positives 0.5] [--miner NAME --miner-kwargs JSON]
        [--save-descriptors DIR]

Trains, for each seed, Conv-AP without BEV (the visual stream on the frozen Stage I bottom: Table 4 ②,
since there are no ImageNet weights offline) and with BEV (BEV²PR), each for ``--minutes`` of CPU time from
cached frozen features; selects the epoch by recall@1 on the validation scenes carved from train; reports
R@1/5/10 on the test split, whole / easy / semi-hard / hard, and the mean over seeds; for the network with
BEV also each stream's descriptor alone (``f_v``, ``f_s``) and the learned fusion weights. The same run computes
two reference descriptors on the test split: a floor (the image as a normalised 32×18 grey thumbnail) and
a ceiling for the structural stream (the ground-truth BEV raster, area-downsampled to 3×10×10, blurred,
L2). These are the synthetic town's numbers: they say what the structural stream adds where appearance
fails, not how bev2pr does on real roads.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import cv2  # noqa: E402
import lightning as L  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from lightning.pytorch.callbacks import ModelCheckpoint  # noqa: E402

from bev2pr.data import BEVPretrainDataModule, ResizeCrop, VPRDataModule  # noqa: E402
from bev2pr.eval import RecallAtK, RetrievalGroundTruth  # noqa: E402
from bev2pr.vpr import BEV2PRModule  # noqa: E402

COLUMNS = [("recall@1", "R@1"), ("recall@5", "R@5"), ("recall@10", "R@10"), ("easy/recall@1", "E@1"),
           ("semi_hard/recall@1", "SH@1"), ("hard/recall@1", "H@1"), ("hard/recall@5", "H@5")]


def recall_of(desc: np.ndarray, rows: np.ndarray, gt: RetrievalGroundTruth) -> dict[str, float]:
    metric = RecallAtK(gt, k=(1, 5, 10))
    metric.update(torch.from_numpy(desc).float(), torch.from_numpy(rows))
    return {k: float(v) for k, v in metric.compute().items()}


def l2(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def thumbnails(dm: VPRDataModule, rows: np.ndarray) -> np.ndarray:
    """Normalised 32×18 grey thumbnails of the original images."""
    out = []
    for i in rows:
        img = cv2.imread(str(dm.images.samples.image_path(int(i))), cv2.IMREAD_GRAYSCALE)
        t = cv2.resize(img, (32, 18), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
        out.append((t - t.mean()) / max(float(t.std()), 1e-6))
    return l2(np.stack(out))


def pooled_bev(maps: np.ndarray) -> np.ndarray:
    """``(3, 200, 200)`` BEV maps, area-downsampled to 3×10×10 and blurred, as one row."""
    return np.stack([cv2.GaussianBlur(cv2.resize(c, (10, 10), interpolation=cv2.INTER_AREA), (3, 3), 0.8)
                     for c in maps.astype(np.float32)]).ravel()


def bev_rasters(bdm: BEVPretrainDataModule, rows: np.ndarray) -> np.ndarray:
    """Ground-truth BEV rasters, pooled (:func:`pooled_bev`), L2."""
    s = bdm.images.samples
    return l2(np.stack([pooled_bev(bdm.val_set.gt(s.token[i], s.location[i], s.rotation[i], s.translation[i]))
                        for i in rows]))


@torch.no_grad()
def predicted_bev(stage1_path: str, bdm: BEVPretrainDataModule, rows: np.ndarray) -> np.ndarray:
    """Stage I's predicted BEV probabilities, pooled like the ground truth, L2: the signal the frozen
    structural stream starts from, before any Stage II training."""
    from bev2pr.vpr.module import load_stage1

    model, _ = load_stage1(stage1_path)
    model.eval()
    out = []
    for i in rows:
        item = bdm.images.item(int(i))
        prob = model(item["image"][None], *(item[k][None] for k in ("intrinsics", "post_rot", "post_tran",
                                                                     "bev_from_camera"))).sigmoid()[0]
        out.append(pooled_bev(prob.numpy()))
    return l2(np.stack(out))


class ValidationHistory(L.Callback):
    """Validation R@1, whole and hard, after every epoch: where the selected epoch lies in the run."""

    def __init__(self) -> None:
        self.whole: list[float] = []
        self.hard: list[float] = []

    def on_train_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:  # after validation
        m = trainer.callback_metrics
        self.whole.append(float(m.get("val/recall@1", np.nan)))
        self.hard.append(float(m.get("val/hard/recall@1", np.nan)))

    def line(self) -> str:
        return ("val R@1 by epoch " + " ".join(f"{v:.0f}" for v in self.whole)
                + "; val hard R@1 " + " ".join(f"{v:.0f}" for v in self.hard))


def train_and_test(args, structural: bool, seed: int, workdir: Path,
                   gt: RetrievalGroundTruth) -> tuple[dict[str, float], int, float]:
    L.seed_everything(seed, verbose=False)
    dm = VPRDataModule(args.dataroot, index_dir=args.index, transform=ResizeCrop(args.size), batch_size=args.batch,
                       n_negatives=6, val_fraction=args.val_fraction, load_images=False, num_workers=0,
                       pin_memory=False, cache_dir=args.cache, seed=seed, hard_positive_fraction=args.hard_positives)
    module = BEV2PRModule(args.stage1, aggregator="convap", aggregator_kwargs={"s1": 2, "s2": 2},
                          structural=structural, share_bottom=True, lr=args.lr, new_lr=args.new_lr,
                          bev_tap=args.bev_tap, structural_aggregator=args.structural_aggregator,
                          structural_aggregator_kwargs=args.structural_kwargs, normalize_bev=args.normalize_bev,
                          bev_augment=args.bev_augment if structural else None, miner=args.miner,
                          miner_kwargs=args.miner_kwargs, feature_cache_dir=f"{args.cache}/vpr")
    ckpt = ModelCheckpoint(dirpath=workdir / f"{'bev' if structural else 'plain'}-{seed}", monitor="val/recall@1",
                           mode="max", save_top_k=1)
    history = ValidationHistory()
    trainer = L.Trainer(max_epochs=args.epochs or 1000, max_time={"minutes": args.minutes}, logger=False,
                        callbacks=[ckpt, history], enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, log_every_n_steps=10)
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm)
    train_s = time.perf_counter() - t0
    print(f"[seed {seed}] {'with' if structural else 'without'} BEV: {history.line()}", flush=True)
    out = trainer.test(module, datamodule=dm, ckpt_path=ckpt.best_model_path, verbose=False, weights_only=False)[0]
    res = {k.removeprefix("test/"): float(v) for k, v in out.items()}
    if structural:  # each stream on its own, and the fusion's learned weights
        streams = stream_descriptors(module, dm)
        rows = np.concatenate([b.numpy() for b in streams.pop("id")])
        streams = {name: np.concatenate(desc) for name, desc in streams.items()}
        for name, desc in streams.items():
            res |= {f"{name}:{k}": v for k, v in recall_of(desc, rows, gt).items()}
        res |= {"w_v": module.net.w_v.item(), "w_s": module.net.w_s.item()}
        if args.save_descriptors:  # each stream's test descriptors, for fusion studies after the run
            out_dir = Path(args.save_descriptors)
            out_dir.mkdir(parents=True, exist_ok=True)
            np.savez(out_dir / f"bev-seed{seed}.npz", rows=rows, w_v=res["w_v"], w_s=res["w_s"],
                     **streams)
    return res, trainer.current_epoch, train_s


@torch.no_grad()
def stream_descriptors(module: BEV2PRModule, dm: VPRDataModule) -> dict[str, list]:
    """The visual and structural descriptors of the test split (the module's feature cache is open)."""
    module.eval()
    out: dict[str, list] = {"visual": [], "structural": [], "id": []}
    for batch in dm.test_dataloader():
        d = module(batch)
        out["visual"].append(d.visual.float().numpy())
        out["structural"].append(d.structural.float().numpy())
        out["id"].append(batch["id"])
    return out


def row(name: str, res: dict[str, float]) -> str:
    return f"{name:<34}" + "".join(f"{res.get(k, float('nan')):>7.1f}" for k, _ in COLUMNS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stage1", required=True, help="Stage I checkpoint (bev2pr bev fit on the same town)")
    ap.add_argument("--dataroot", default="data/synth")
    ap.add_argument("--index", default="data/synth-index")
    ap.add_argument("--cache", default="data/cache")
    ap.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(352, 128))
    ap.add_argument("--minutes", type=float, default=4.0, help="training budget of each run")
    ap.add_argument("--val-fraction", type=float, default=0.25,
                    help="training scenes carved off for epoch selection (0.15 leaves 9 validation queries here)")
    ap.add_argument("--epochs", type=int, help="also stop after this many epochs (same work on any machine)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--new-lr", type=float, default=1e-3, help="learning rate of the randomly initialised parts")
    ap.add_argument("--batch", type=int, default=8, help="tuples per batch")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bev-tap", default="bottleneck", choices=["bottleneck", "splat", "decoder", "map"],
                    help="the Stage I features the structural stream refines")
    ap.add_argument("--structural-aggregator", default="gem", help="the structural stream's pooling (paper: gem)")
    ap.add_argument("--structural-kwargs", type=json.loads, default={},
                    help='its options as JSON, e.g. \'{"s1": 4, "s2": 4}\'')
    ap.add_argument("--bev-augment", type=json.loads, default=None,
                    help='random camera motion of the BEV features in training, e.g. \'{"shift_m": 2, "yaw_deg": 10}\'')
    ap.add_argument("--normalize-bev", action="store_true", help="the BEV features by their mean magnitude")
    ap.add_argument("--hard-positives", type=float, default=0.0,
                    help="chance that a tuple's positive is an other-light one (hard_positive_fraction)")
    ap.add_argument("--miner", default="tuple", help="tuple (the data's tuples) or a pytorch-metric-learning miner")
    ap.add_argument("--miner-kwargs", type=json.loads, default={}, help="its options as JSON")
    ap.add_argument("--save-descriptors", help="folder for each BEV run's test descriptors (visual, structural)")
    ap.add_argument("--variants", nargs="*", choices=["plain", "bev"], default=["plain", "bev"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if not Path(args.stage1).is_file():
        raise SystemExit(f"--stage1 {args.stage1} does not exist: train Stage I first "
                         "(bev2pr bev fit --config configs/synthetic/bev_pretrain.yaml)")

    dm = VPRDataModule(args.dataroot, index_dir=args.index, transform=ResizeCrop(args.size), num_workers=0,
                       val_fraction=args.val_fraction, cache_dir=args.cache)
    dm.setup("test")
    rows = dm.rows("test")
    gt = RetrievalGroundTruth.from_index(dm.index, split=dm.splits)
    bdm = BEVPretrainDataModule(args.dataroot, index_dir=args.index, transform=ResizeCrop(args.size), num_workers=0,
                                cache_dir=args.cache)
    bdm.setup("test")
    refs = {"floor: 32×18 grey thumbnail": recall_of(thumbnails(dm, rows), rows, gt),
            "Stage I's predicted BEV 3×10×10": recall_of(predicted_bev(args.stage1, bdm, rows), rows, gt),
            "ceiling: ground-truth BEV 3×10×10": recall_of(bev_rasters(bdm, rows), rows, gt)}

    results: dict[str, list[dict[str, float]]] = {"Conv-AP without BEV": [], "Conv-AP with BEV (BEV²PR)": []}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            for name, structural in zip(results, (False, True)):
                if ("bev" if structural else "plain") not in args.variants:
                    continue
                res, epochs, secs = train_and_test(args, structural, seed, Path(tmp), gt)
                results[name].append(res)
                print(f"[seed {seed}] {name}: {epochs} epochs in {secs / 60:.1f} min; " + row("", res).strip(),
                      flush=True)
                if structural:
                    print(f"[seed {seed}]   w_v {res['w_v']:.3f}, w_s {res['w_s']:.3f}; "
                          + "; ".join(f"{n} alone " + row("", {k: res[f'{n}:{k}'] for k, _ in COLUMNS}).strip()
                                      for n in ("visual", "structural")), flush=True)

    n_q = int(refs["floor: 32×18 grey thumbnail"]["queries"])
    print(f"\nSynthetic town (default), test split, {n_q} queries; {len(args.seeds)} seeds, {args.minutes:g} min each "
          f"({args.threads} threads). The synthetic town's numbers, not the paper's.")
    print(f"{'descriptor':<34}" + "".join(f"{h:>7}" for _, h in COLUMNS))
    for name, res in refs.items():
        print(row(name, res))
    for name, runs in results.items():
        if not runs:
            continue
        mean = {k: float(np.mean([r.get(k, np.nan) for r in runs])) for k, _ in COLUMNS}
        print(row(f"{name}, mean", mean))
        for seed, r in zip(args.seeds, runs):
            print(row(f"  seed {seed}", r))
        for stream in ("visual", "structural"):
            if f"{stream}:recall@1" in runs[0]:
                print(row(f"  {stream} stream alone, mean",
                          {k: float(np.mean([r[f"{stream}:{k}"] for r in runs])) for k, _ in COLUMNS}))
        if "w_v" in runs[0]:
            print(f"  learned fusion weights, mean: w_v {np.mean([r['w_v'] for r in runs]):.3f}, "
                  f"w_s {np.mean([r['w_s'] for r in runs]):.3f}")
    if not all(results.values()):
        return
    hard = [np.mean([r.get("hard/recall@1", np.nan) for r in runs]) for runs in results.values()]
    whole = [np.mean([r.get("recall@1", np.nan) for r in runs]) for runs in results.values()]
    print(f"\nhard R@1: {hard[1]:.1f} with BEV vs {hard[0]:.1f} without ({hard[1] - hard[0]:+.1f}; target ≥ +10); "
          f"whole R@1: {whole[1]:.1f} vs {whole[0]:.1f} ({whole[1] - whole[0]:+.1f}; target ≥ 0)")


if __name__ == "__main__":
    main()
