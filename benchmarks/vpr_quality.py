"""Stage II quality on the default synthetic town: the paper's Table 4 rows, against a floor, a ceiling and the
untrained pooling of Stage I's own maps, over one or several Stage I models.

    python benchmarks/vpr_quality.py --stage1 runs/s1a/version_0/checkpoints/last.ckpt [runs/s1b/…/last.ckpt …]
        [--epochs 3] [--seeds 0 1 2] [--layout '{"grid": 10, "hidden": 32}'] [--structural-dim 300]
        [--fusion-weights 0.5 1 2 3 4 6] [--variants t4-2 t4-4] [--val-fraction 0.15] [--aggregator convap]
        [--lr 1e-4] [--new-lr 1e-3] [--visual-weights imagenet] [--no-visual-head] [--mining '{"pool": 1000}']
        [--bev-tap bottleneck|splat|decoder|map] [--structural-aggregator gem] [--structural-kwargs JSON]
        [--structural-head 512] [--refinement-strides 2 2 2 2] [--gamma 1] [--w-s-init 1] [--warmup 0]
        [--normalize-bev] [--bev-augment JSON]
        [--hard-positives 0.5] [--augment '{"brightness": 0.8}' --augment-views 4 --augment-p 0.5]
        [--json out.json]

Trains, for each seed, each asked row of the paper's Table 4 — ② the visual stream on the frozen Stage I bottom
without the structural stream, ④ BEV²PR; ① and ③ on a trunk Stage I never trained (Stage I's trunk from
``--visual-weights``, ImageNet by default) — for a fixed number of epochs from cached frozen features, on the same
tuples for every row of a seed. The epoch is chosen on the validation scenes carved from train (the scenes Stage I
left out), by ``--monitor`` (default: the mean of the easy, semi-hard and hard R@1). Reports R@1/5/10 on the test
split, whole / easy / semi-hard / hard, as mean ± std over the seeds and per seed, the per-seed difference of each
pair (④ − ②: the structural stream's own effect on the same bottom; ④ − ①: Table 3's pair), and for the rows with
BEV each stream's descriptor alone and the fusion weights. References on the test split: a floor (the image as a
normalised 32×18 grey thumbnail), each Stage I's predicted maps pooled to 3×10×10 without any training, a ceiling
(the ground-truth raster pooled alike) and, for each Stage I that started from ImageNet weights, that trunk
untrained, block 16 GeM-pooled (:func:`bev2pr.report.imagenet_gem_descriptors`): what appearance alone gives.

With several ``--stage1`` checkpoints every (Stage I, Stage II seed) pair is one run: the table gives each Stage
I's val mIoU (its last epoch, the checkpoint used) and wall minutes (run folder's config.yaml to the checkpoint),
the mean ± std over all pairs, the std between Stage I models (of their per-Stage-I means) beside the std within
one (the mean of the per-Stage-I stds over Stage II seeds), each pair's ④ − ② and which runs meet the issue's
targets. These are the synthetic town's numbers: they say what the structural stream adds where appearance
fails, not how bev2pr does on real roads.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import _common
import cv2
import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from bev2pr.aggregators import PAPER_640
from bev2pr.app.report.references import IMAGENET_GEM, imagenet_gem_descriptors
from bev2pr.backbone import imagenet_trunk
from bev2pr.data import BEVPretrainDataModule, ResizeCrop, VPRDataModule
from bev2pr.eval import RecallAtK, RetrievalGroundTruth
from bev2pr.eval.references import l2_rows, pooled_map_descriptor, thumbnail_descriptor
from bev2pr.utils.io import write_text_atomic
from bev2pr.vpr import BEV2PRModule

COLUMNS = [("recall@1", "R@1"), ("recall@5", "R@5"), ("recall@10", "R@10"), ("easy/recall@1", "E@1"),
           ("semi_hard/recall@1", "SH@1"), ("hard/recall@1", "H@1"), ("hard/recall@5", "H@5")]


def recall_of(desc: np.ndarray, rows: np.ndarray, gt: RetrievalGroundTruth) -> dict[str, float]:
    metric = RecallAtK(gt, k=(1, 5, 10))
    metric.update(torch.from_numpy(desc).float(), torch.from_numpy(rows))
    return {k: float(v) for k, v in metric.compute().items()}


def thumbnails(dm: VPRDataModule, rows: np.ndarray) -> np.ndarray:
    """Normalised 32×18 grey thumbnails of the original images, L2."""
    return l2_rows(np.stack([thumbnail_descriptor(cv2.imread(str(dm.images.samples.image_path(int(i))),
                                                             cv2.IMREAD_GRAYSCALE)) for i in rows]))


def bev_rasters(bdm: BEVPretrainDataModule, rows: np.ndarray) -> np.ndarray:
    """Ground-truth BEV rasters, pooled (:func:`pooled_map_descriptor`), L2."""
    s = bdm.images.samples
    return l2_rows(np.stack([pooled_map_descriptor(bdm.val_set.gt(s.token[i], s.location[i], s.rotation[i],
                                                                  s.translation[i])) for i in rows]))


@torch.no_grad()
def predicted_bev(stage1_path: str, bdm: BEVPretrainDataModule, rows: np.ndarray) -> np.ndarray:
    """Stage I's predicted BEV probabilities, pooled like the ground truth, L2: the signal the frozen
    structural stream starts from, before any Stage II training."""
    from bev2pr.vpr.checkpoint import load_stage1

    model, _ = load_stage1(stage1_path)
    model.eval()
    out = []
    for i in rows:
        item = bdm.images.item(int(i))
        prob = model(item["image"][None], *(item[k][None] for k in ("intrinsics", "post_rot", "post_tran",
                                                                     "bev_from_camera"))).sigmoid()[0]
        out.append(pooled_map_descriptor(prob.numpy()))
    return l2_rows(np.stack(out))


class ValidationHistory(L.Callback):
    """Validation R@1 after every epoch (balanced, whole, hard): where the selected epoch lies in the run."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float]] = []

    def on_train_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:  # after validation
        m = trainer.callback_metrics
        self.rows.append(tuple(float(m.get(f"val/{k}", np.nan)) for k in
                               ("balanced/recall@1", "recall@1", "hard/recall@1")))

    def line(self) -> str:
        return "val balanced / whole / hard R@1 by epoch: " + " ".join("/".join(f"{v:.0f}" for v in r)
                                                                         for r in self.rows)


#: Paper Table 4: (structural stream, shared Stage I bottom). ① is also Table 3's "without BEV" (its trunk never
#: saw Stage I: from --visual-weights, ImageNet by default), ④ is BEV²PR.
VARIANTS = {"t4-1": (False, False), "t4-2": (False, True), "t4-3": (True, False), "t4-4": (True, True)}
NAMES = {"t4-1": "① own trunk, no BEV (Table 3 w/o)", "t4-2": "② Stage I bottom, no BEV",
         "t4-3": "③ own trunk + BEV stream", "t4-4": "④ BEV²PR (shared + BEV)"}


def aggregator_kwargs(args, visual_dim: int) -> dict:
    """``PAPER_640``'s setting, with MixVPR's input at ``--size`` (stride 32) and NetVLAD's clusters filling
    ``visual_dim`` (640 without BEV, 512 with it, as configs/vpr/)."""
    if args.aggregator_kwargs is not None:
        return args.aggregator_kwargs
    kw = dict(PAPER_640.get(args.aggregator, {}))
    if args.aggregator == "mixvpr":
        kw |= {"in_h": args.size[1] // 32, "in_w": args.size[0] // 32}
    if args.aggregator == "netvlad":
        kw["num_clusters"] = visual_dim // kw["local_dim"]
    return kw


def run_name(stage1: str) -> str:
    """A Stage I checkpoint's short name: its run folder's (``bev_s11-version_0``) or its own stem."""
    p = Path(stage1)
    return f"{p.parent.parent.parent.name}-{p.parent.parent.name}" if p.parent.name == "checkpoints" else p.stem


def train_and_test(args, stage1: str, variant: str, seed: int, workdir: Path,
                   gt: RetrievalGroundTruth) -> tuple[dict[str, float], int, float]:
    structural, share = VARIANTS[variant]
    L.seed_everything(seed, verbose=False)
    dm = VPRDataModule(args.dataroot, index_dir=args.index, transform=ResizeCrop(args.size), batch_size=args.batch,
                       n_negatives=6, val_fraction=args.val_fraction, load_images=False, num_workers=0,
                       pin_memory=False, cache_dir=args.cache, seed=seed, hard_positive_fraction=args.hard_positives,
                       augment=args.augment, augment_views=args.augment_views, augment_p=args.augment_p)
    bev_only = dict(structural_layout=args.layout, structural_dim=args.structural_dim,
                    fusion_weights=args.fusion_weights, bev_tap=args.bev_tap,
                    structural_aggregator=args.structural_aggregator,
                    structural_aggregator_kwargs=args.structural_kwargs, normalize_bev=args.normalize_bev,
                    bev_augment=args.bev_augment, structural_head=args.structural_head, w_s_init=args.w_s_init,
                    structural_warmup_epochs=args.warmup, refinement_strides=args.refinement_strides,
                    gamma=args.gamma) if structural else {"bev_tap": args.bev_tap}
    module = BEV2PRModule(stage1, aggregator=args.aggregator,
                          aggregator_kwargs=aggregator_kwargs(args, 640 - args.structural_dim if structural else 640),
                          structural=structural, share_bottom=share, visual_head=args.visual_head,
                          visual_weights=args.visual_weights, lr=args.lr,
                          new_lr=args.new_lr, miner=args.miner, miner_kwargs=args.miner_kwargs,
                          negative_mining=args.mining, feature_cache_dir=f"{args.cache}/vpr", pictures=0, **bev_only)
    run = f"{run_name(stage1)}-{variant}-seed{seed}"
    ckpt = ModelCheckpoint(dirpath=workdir / run, monitor=args.monitor, mode="max", save_top_k=1)
    history = ValidationHistory()
    trainer = L.Trainer(max_epochs=args.epochs, logger=False, callbacks=[ckpt, history], enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, log_every_n_steps=10)
    _, train_s = _common.timed_result(lambda: trainer.fit(module, datamodule=dm))
    print(f"[seed {seed}] {variant}: {history.line()}", flush=True)
    out = trainer.test(module, datamodule=dm, ckpt_path=ckpt.best_model_path, verbose=False, weights_only=False)[0]
    res = {k.removeprefix("test/"): float(v) for k, v in out.items()}
    res["epoch"] = float(torch.load(ckpt.best_model_path, map_location="cpu", weights_only=True)["epoch"])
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
            np.savez(out_dir / f"{run}.npz", rows=rows, w_v=res["w_v"], w_s=res["w_s"], **streams)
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


def row(name: str, res: dict[str, float], name_width: int = 40, width: int = 7) -> str:
    return f"{name:<{name_width}}" + "".join(f"{res.get(k, float('nan')):>{width}.1f}" for k, _ in COLUMNS)


def table_row(name: str, res: dict[str, float]) -> str:
    """A row of the final table (wider than the progress lines)."""
    return row(name, res, 44, 11)


def mean_std_row(name: str, runs: list[dict[str, float]], prefix: str = "") -> str:
    cells = []
    for k, _ in COLUMNS:
        v = np.array([r.get(prefix + k, np.nan) for r in runs])
        cells.append(f"{np.mean(v):5.1f}±{np.std(v):<4.1f}" if len(v) > 1 else f"{v[0]:>10.1f}")
    return f"{name:<40}" + "".join(f"{c:>11}" for c in cells)


def main() -> None:
    ap = _common.argument_parser(__doc__)
    ap.add_argument("--stage1", required=True, nargs="+",
                    help="Stage I checkpoints (bev2pr bev fit on the same town, the same validation carve); several: "
                         "every Stage II seed runs on each")
    _common.add_common_arguments(ap, "dataroot", "index", "cache", size="352x128")
    ap.add_argument("--epochs", type=int, default=3, help="epochs of each run: the same work on any machine")
    _common.add_common_arguments(ap, "val_fraction")
    ap.add_argument("--monitor", default="val/balanced/recall@1", help="the validation score that selects the epoch")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--variants", nargs="*", choices=list(VARIANTS), default=["t4-2", "t4-4"],
                    help="paper Table 4 rows: t4-2 against t4-4 is the structural stream's own effect, t4-1 "
                         "against t4-4 is Table 3's pair; none (`--variants` alone): the references only")
    ap.add_argument("--aggregator", default="convap", help="the visual stream's aggregator (paper Table 3's six)")
    ap.add_argument("--aggregator-kwargs", type=json.loads, default=None,
                    help="its options as JSON (default: configs/vpr/'s 640-d setting at --size)")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--new-lr", type=float, default=None,
                    help="learning rate of the randomly initialised parts (default: --lr for every part, as the "
                         "synthetic configs; 1e-3 unlearns Stage I's features in the first epoch)")
    ap.add_argument("--augment", type=json.loads, default=None,
                    help='photometric views of the training images, e.g. \'{"brightness": 0.8, "contrast": 0.5, '
                         '"saturation": 0.5}\' (VPRDataModule augment)')
    ap.add_argument("--augment-views", type=int, default=4, help="augmented views of each training image")
    ap.add_argument("--augment-p", type=float, default=0.5, help="chance a tuple image is one of its views")
    ap.add_argument("--batch", type=int, default=8, help="tuples per batch")
    _common.add_common_arguments(ap, "threads")
    ap.add_argument("--visual-weights", default="imagenet",
                    help="weights of the visual stream's own parts (conv_head; ① and ③: the whole trunk): imagenet "
                         "(the synthetic configs', Stage I's trunk), none or a file")
    ap.add_argument("--visual-head", action=argparse.BooleanOptionalAction, default=True,
                    help="the visual stream ends at conv_head (paper §IV-B; --no-visual-head: block 16)")
    ap.add_argument("--bev-tap", default="bottleneck", choices=["bottleneck", "splat", "decoder", "map"],
                    help="the Stage I features the structural stream refines")
    ap.add_argument("--structural-aggregator", default="gem", help="the structural stream's pooling (paper: gem)")
    ap.add_argument("--structural-kwargs", type=json.loads, default={},
                    help='its options as JSON, e.g. \'{"s1": 4, "s2": 4}\'')
    ap.add_argument("--structural-head", type=int, default=0,
                    help="channels of an expansion (1×1 conv, BN, SiLU) before the structural pooling (0: none)")
    ap.add_argument("--refinement-strides", type=int, nargs=4, default=None,
                    help="strides of the refinement's first four stages (default: the tap's; MobileSal: 2 2 2 2)")
    ap.add_argument("--gamma", type=float, default=1.0, help="weight γ of the structural head's loss")
    ap.add_argument("--w-s-init", type=float, default=1.0, help="initial fusion weight w_s")
    ap.add_argument("--warmup", type=int, default=0, help="epochs of the structural loss alone before the joint one")
    ap.add_argument("--bev-augment", type=json.loads, default=None,
                    help='random camera motion of the BEV features in training, e.g. \'{"shift_m": 2, "yaw_deg": 10}\'')
    ap.add_argument("--normalize-bev", action="store_true", help="the BEV features by their mean magnitude")
    ap.add_argument("--hard-positives", type=float, default=0.0,
                    help="chance that a tuple's positive is an other-light one (hard_positive_fraction)")
    ap.add_argument("--miner", default="tuple", help="tuple (the data's tuples) or a pytorch-metric-learning miner")
    ap.add_argument("--miner-kwargs", type=json.loads, default={}, help="its options as JSON")
    ap.add_argument("--mining", type=json.loads, default=None,
                    help='hard negatives, e.g. \'{"pool": 1000, "refresh_every": 1}\' (negative_mining)')
    ap.add_argument("--layout", type=json.loads, default=None,
                    help='the layout structural stream, e.g. \'{"grid": 10, "hidden": 32}\' (structural_layout; '
                         'needs --bev-tap map and --structural-dim classes × cells)')
    ap.add_argument("--structural-dim", type=int, default=128, help="length of the structural descriptor (of 640)")
    ap.add_argument("--fusion-weights", type=float, nargs="+", default=None,
                    help="choose w_s among these on the validation scenes (fusion_weights; default: learned)")
    ap.add_argument("--no-references", action="store_true", help="skip the floor, ceiling and untrained pooling")
    ap.add_argument("--save-descriptors", help="folder for each BEV run's test descriptors (visual, structural)")
    ap.add_argument("--json", help="write every run's numbers here")
    args = _common.apply_common_arguments(ap.parse_args())
    for path in args.stage1:
        if not Path(path).is_file():
            raise SystemExit(f"--stage1 {path} does not exist: train Stage I first "
                             "(bev2pr bev fit --config configs/synthetic/bev_pretrain.yaml)")

    dm = VPRDataModule(args.dataroot, index_dir=args.index, transform=ResizeCrop(args.size), num_workers=0,
                       val_fraction=args.val_fraction, cache_dir=args.cache)
    dm.setup("test")
    rows = dm.rows("test")
    gt = dm.retrieval_ground_truth()
    stage1_info = [read_stage1_info(path) for path in args.stage1]
    shared: dict[str, dict[str, float]] = {}
    refs: list[dict[str, dict[str, float]]] = [{} for _ in args.stage1]  # per Stage I
    if not args.no_references:
        bdm = BEVPretrainDataModule(args.dataroot, index_dir=args.index, transform=ResizeCrop(args.size),
                                    num_workers=0, cache_dir=args.cache, val_fraction=args.val_fraction)
        bdm.setup("test")
        shared = {FLOOR: recall_of(thumbnails(dm, rows), rows, gt),
                  CEILING: recall_of(bev_rasters(bdm, rows), rows, gt)}
        for j, path in enumerate(args.stage1):
            refs[j] = {POOLED: recall_of(predicted_bev(path, bdm, rows), rows, gt)}
        for trunk in dict.fromkeys(i["imagenet_trunk"] for i in stage1_info if i["imagenet_trunk"]):
            images = [bdm.images.item(int(i))["image"] for i in rows]
            shared[IMAGENET_GEM.format(trunk=trunk)] = recall_of(imagenet_gem_descriptors(trunk, images), rows, gt)
        for name, res in [*shared.items(), *((f"{n} (Stage I {j})", r) for j, d in enumerate(refs)
                                             for n, r in d.items())]:
            print(f"{name}: " + row("", res).strip(), flush=True)  # now, too: the runs take long

    # results[variant][j][i]: Stage I j, Stage II seed i
    results: dict[str, list[list[dict[str, float]]]] = {v: [[] for _ in args.stage1] for v in args.variants}
    minutes: dict[str, list[float]] = {v: [] for v in args.variants}
    with tempfile.TemporaryDirectory() as tmp:
        for j, path in enumerate(args.stage1):
            for seed in args.seeds:
                for variant in args.variants:
                    res, epochs, secs = train_and_test(args, path, variant, seed, Path(tmp), gt)
                    results[variant][j].append(res)
                    minutes[variant].append(secs / 60)
                    print(f"[Stage I {j}, seed {seed}] {variant}: {epochs} epochs in {secs / 60:.1f} min, best epoch "
                          f"{res['epoch']:.0f}; " + row("", res).strip(), flush=True)
                    if "w_v" in res:
                        print(f"[Stage I {j}, seed {seed}]   w_v {res['w_v']:.3f}, w_s {res['w_s']:.3f}; "
                              + "; ".join(f"{n} alone " + row("", {k: res[f'{n}:{k}'] for k, _ in COLUMNS}).strip()
                                          for n in ("visual", "structural")), flush=True)

    measured = [*shared.values(), *(r for runs in results.values() for per in runs for r in per)]
    n_q = int(measured[0]["queries"]) if measured else len(rows)  # queries with a positive
    print(f"\nSynthetic town (default), test split ({n_q} queries); {len(args.stage1)} Stage I × seeds {args.seeds}, "
          f"{args.epochs} epochs each ({args.threads} threads), epoch chosen by {args.monitor} on the validation "
          f"scenes. The synthetic town's numbers, not the paper's.")
    for j, (path, info) in enumerate(zip(args.stage1, stage1_info)):
        print(f"Stage I {j}: {path}: val mIoU {info['miou']:.3f} (epoch {info['epoch']}), "
              f"{info['minutes']:.1f} min")
    for v in args.variants:
        print(f"{NAMES[v]}: {np.mean(minutes[v]):.1f} min a run (feature cache built in the first)")
    print(f"{'descriptor':<44}" + "".join(f"{h:>11}" for _, h in COLUMNS))
    for name, res in shared.items():
        print(table_row(name, res))
    for j, d in enumerate(refs):
        for name, res in d.items():
            print(table_row(f"{name}, Stage I {j}", res))
    for variant, per_stage1 in results.items():
        flat = sum(per_stage1, [])
        print(mean_std_row(f"{NAMES[variant]}, mean±std", flat))
        for j, runs in enumerate(per_stage1):
            for seed, r in zip(args.seeds, runs):
                print(table_row(f"  Stage I {j}, seed {seed}", r))
        spread = summarise(per_stage1)
        print(f"  std between Stage I / within one (whole R@1): {spread['recall@1']['between']:.1f} / "
              f"{spread['recall@1']['within']:.1f}; (hard R@1): {spread['hard/recall@1']['between']:.1f} / "
              f"{spread['hard/recall@1']['within']:.1f}")
        for stream in ("visual", "structural"):
            if f"{stream}:recall@1" in flat[0]:
                print(mean_std_row(f"  {stream} stream alone", flat, prefix=f"{stream}:"))
        if "w_v" in flat[0]:
            print(f"  fusion weights, mean: w_v {np.mean([r['w_v'] for r in flat]):.3f}, "
                  f"w_s {np.mean([r['w_s'] for r in flat]):.3f}")
    for without, with_ in (("t4-2", "t4-4"), ("t4-1", "t4-4"), ("t4-1", "t4-3")):
        if without in results and with_ in results:
            for key, label in (("hard/recall@1", "hard R@1"), ("recall@1", "whole R@1")):
                d = pair_deltas(results[without], results[with_], key)
                print(f"{with_} − {without}, {label}: mean {np.mean(d):+.1f} ± {np.std(d):.1f}; per run "
                      + " ".join(f"{v:+.1f}" for v in d))
    if "t4-4" in results:
        for line in target_lines(results, refs, shared):
            print(line)
    if args.json:
        record = {"args": dict(vars(args)), "references": shared, "stage1_references": refs, "stage1": stage1_info,
                  "results": results}
        write_text_atomic(Path(args.json), json.dumps(record, indent=1, default=str))


FLOOR, POOLED, CEILING = ("floor: 32×18 grey thumbnail", "Stage I's predicted BEV 3×10×10 (untrained)",
                          "ceiling: ground-truth BEV 3×10×10")


def read_stage1_info(path: str) -> dict:
    """A Stage I checkpoint's val mIoU (of the epoch it holds), its epoch, the wall minutes of its run (from the run
    folder's ``config.yaml``, written as the fit starts, to the checkpoint file; NaN outside a run folder) and the
    trunk it started from ImageNet weights (``None``: it did not)."""
    ck = torch.load(path, map_location="cpu", weights_only=True)
    miou = float("nan")
    for state in ck.get("callbacks", {}).values():
        if isinstance(state, dict) and state.get("monitor") == "val/miou" and state.get("current_score") is not None:
            miou = float(state["current_score"])
    config = Path(path).parent.parent / "config.yaml"
    minutes = (Path(path).stat().st_mtime - config.stat().st_mtime) / 60 if config.is_file() else float("nan")
    return {"miou": miou, "epoch": int(ck.get("epoch", -1)) + 1, "minutes": minutes,
            "imagenet_trunk": imagenet_trunk(ck.get("hyper_parameters", {}))}


def summarise(per_stage1: list[list[dict[str, float]]],
              keys: tuple[str, ...] = ("recall@1", "hard/recall@1")) -> dict[str, dict[str, float]]:
    """Runs grouped by Stage I (``per_stage1[j][i]``: Stage I ``j``, Stage II seed ``i``) → for each key the mean and
    std over all runs, the std between Stage I models (of their means over seeds) and the std within one (the
    mean over Stage I models of their std over seeds); population stds (``ddof=0``)."""
    out = {}
    for key in keys:
        v = [np.array([r.get(key, np.nan) for r in runs]) for runs in per_stage1]
        flat = np.concatenate(v)
        out[key] = {"mean": float(flat.mean()), "std": float(flat.std()),
                    "between": float(np.std([x.mean() for x in v])), "within": float(np.mean([x.std() for x in v]))}
    return out


def pair_deltas(without: list[list[dict]], with_: list[list[dict]], key: str) -> list[float]:
    """``with − without`` of ``key`` for each (Stage I, seed) run, in Stage I then seed order."""
    return [b.get(key, np.nan) - a.get(key, np.nan) for wo, wi in zip(without, with_) for a, b in zip(wo, wi)]


def target_lines(results: dict, refs: list[dict], shared: dict) -> list[str]:
    """Issue 42's targets for ④: (a) ≥ its Stage I's untrained pooling +3 whole and +3 hard R@1 on the mean, and ≥
    it in every run; (b) ② ≥ the thumbnail on easy R@1 and ≥ 55 whole on the mean; (c) ≥ each of its streams
    alone +1 whole R@1 in every run; (d) ④ − ② hard ≥ +5 on the mean and > 0 in every run; (e) ≥ the
    ground-truth-map ceiling on whole R@1, on the mean."""
    keys = ("recall@1", "hard/recall@1")
    runs = [(j, r) for j, per in enumerate(results["t4-4"]) for r in per]

    def mean(rs: list[dict], k: str) -> float:
        return float(np.mean([r.get(k, np.nan) for r in rs]))

    lines = []
    if all(POOLED in d for d in refs):
        gain = {k: [r.get(k, np.nan) - refs[j][POOLED].get(k, np.nan) for j, r in runs] for k in keys}
        every = sum(all(gain[k][i] >= 0 for k in keys) for i in range(len(runs)))
        lines.append(f"target a, ④ − its Stage I's untrained pooling ≥ +3 whole / +3 hard on the mean, ≥ 0 in every "
                     f"run: {np.mean(gain['recall@1']):+.1f} / {np.mean(gain['hard/recall@1']):+.1f}, "
                     f"{every}/{len(runs)} runs")
    if "t4-2" in results and FLOOR in shared:
        vis = sum(results["t4-2"], [])
        lines.append(f"target b, ② easy R@1 ≥ the thumbnail's {shared[FLOOR].get('easy/recall@1', np.nan):.1f} and "
                     f"whole ≥ 55 on the mean: {mean(vis, 'easy/recall@1'):.1f} / {mean(vis, 'recall@1'):.1f}")
    if "visual:recall@1" in runs[0][1]:
        ok = [all(r["recall@1"] >= r.get(f"{s}:recall@1", np.nan) + 1 for s in ("visual", "structural"))
              for _, r in runs]
        lines.append(f"target c, ④ ≥ each of its streams alone +1 whole R@1: {sum(ok)}/{len(ok)} runs")
    if "t4-2" in results:
        hard = pair_deltas(results["t4-2"], results["t4-4"], "hard/recall@1")
        lines.append(f"target d, ④ − ② hard ≥ +5 on the mean / > 0 in every run: {np.mean(hard):+.1f} / "
                     f"{sum(d > 0 for d in hard)}/{len(hard)}")
    if CEILING in shared:
        lines.append(f"target e, ④ whole R@1 ≥ the ground-truth-map ceiling's "
                     f"{shared[CEILING].get('recall@1', np.nan):.1f}: {mean([r for _, r in runs], 'recall@1'):.1f}")
    return lines


if __name__ == "__main__":
    main()
