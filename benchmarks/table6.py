"""The paper's Table 6 on the synthetic world: models trained on the default town, tested where they never trained.

    python benchmarks/table6.py --runs runs/tables3 --seeds 41 42 43 \
        [--towns nuscenes-camera=data/synth,data/synth-index \
                 kitti-camera=data/synth-kitticam,data/synth-kitticam-index] \
        [--kitti data/kitti-synth] [--pitched 0=data/kitti-synth 2=data/kitti-p2 5=data/kitti-p5 --pitch-sequence 06] \
        [--json out.json]

Rows (``make table3``'s run folders ``<runs>/<row>/version_<seed>/checkpoints/best.ckpt``, ``--checkpoint``):
the paper's pair with MixVPR, vision (``table3_mixvpr``) and vision + structure (``table3_mixvpr_bev``), and
Conv-AP ② / ④ (``table3_convap`` / ``table3_convap_bev``), all on one Stage I. Two changes, taken apart:

- ``--towns``: the town's own test split as trained (nuScenes' camera) and seen through KITTI's camera (``bev2pr
  synth --camera kitti``; the town, its drives and its conditions stay, the camera changes): R@1 whole / easy /
  semi-hard / hard;
- ``--kitti``: the KITTI Odometry layout of another town (``bev2pr synth --format kitti``), BEVPlace's protocol:
  R@1 per sequence and their mean (the paper's R^E@1: KITTI is all day);
- ``--pitched``: one sequence rendered with the camera pitched down by each angle, read as the level camera the
  KITTI reader assumes: what the structural stream loses.

Each model also gives its two streams alone (the fused descriptor's visual and structural columns). References,
on the same frames: a 32×18 grey thumbnail and Stage I's predicted map pooled to 3×10×10 (both untrained). The
frozen parts (Stage I's bottom and BEV model) are computed once per dataset and shared by every model of the
same Stage I, as ``bev2pr vpr test`` shares its feature cache; the per-model numbers are what ``bev2pr vpr test
--config configs/kitti/eval.yaml --ckpt_path …`` prints. Synthetic-world numbers: they say how the parts
generalise here, not how bev2pr does on the real KITTI.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import _common
import cv2
import numpy as np
import torch
from vpr_quality import recall_of, thumbnails

from bev2pr.data import ResizeCrop, VPRDataModule
from bev2pr.data.kitti import KITTIOdometryDataModule
from bev2pr.eval.references import l2_rows, pooled_map_descriptor, thumbnail_descriptor
from bev2pr.geometry import CAMERA_KEYS
from bev2pr.protocol import TABLE6_SEQUENCES
from bev2pr.synth.config import parse_sequence_values
from bev2pr.utils.io import write_text_atomic
from bev2pr.vpr import BEV2PRModule, read_stage2_checkpoint

ROWS = [("MixVPR, vision", "table3_mixvpr"), ("MixVPR, vision + structure", "table3_mixvpr_bev"),
        ("Conv-AP ② w/o BEV", "table3_convap"), ("Conv-AP ④ BEV²PR", "table3_convap_bev")]
PAPER = {"MixVPR, vision": [93.7, 75.2, 84.3, 95.6, 87.2], "MixVPR, vision + structure": [94.4, 78.1, 85.9, 98.2, 89.2]}


def load_models(runs: Path, seeds: list[int], rows: list[str], checkpoint: str) -> dict[str, list[BEV2PRModule]]:
    models = {}
    for title, row in ROWS:
        if row not in rows:
            continue
        models[title] = []
        for seed in seeds:
            path = runs / row / f"version_{seed}" / "checkpoints" / checkpoint
            module = BEV2PRModule.from_checkpoint(read_stage2_checkpoint(path))
            module.eval()
            models[title].append(module)
    return models


@torch.no_grad()
def frozen_features(net, loader) -> dict[str, np.ndarray]:
    """``block11`` and ``bev`` of every item of ``loader`` (in order), and the images' ids."""
    out: dict[str, list] = {"block11": [], "bev": [], "id": []}
    for batch in loader:
        f = net.frozen(batch["image"], *(batch[k] for k in CAMERA_KEYS), bev=True)
        out["block11"].append(f["block11"].numpy())
        out["bev"].append(f["bev"].numpy())
        out["id"].append(batch["id"].numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


@torch.no_grad()
def descriptors(module: BEV2PRModule, frozen: dict[str, np.ndarray], batch: int = 64) -> dict[str, np.ndarray]:
    """Fused, visual and structural descriptors of every frozen row (the streams as the fused columns hold them,
    each L2-normalised, as ``bev2pr report`` splits them)."""
    names = ("block11", "bev") if module.net.structural else ("block11",)
    fused = []
    for s in range(0, len(frozen["id"]), batch):
        fused.append(module.net.from_frozen({k: torch.from_numpy(frozen[k][s:s + batch]) for k in names})
                     .fused.float().numpy())
    fused = np.concatenate(fused)
    out = {"fused": fused}
    if module.net.structural:
        d_s = module.net.structural_dim
        out["visual"], out["structural"] = l2_rows(fused[:, :-d_s]), l2_rows(fused[:, -d_s:])
    return out


def mean_std(values: list[float]) -> str:
    v = np.array(values, dtype=float)
    return f"{np.nanmean(v):.1f}" + (f" ± {np.nanstd(v):.1f}" if len(v) > 1 else "")


def evaluate(models: dict[str, list[BEV2PRModule]], dm, gt, rows: np.ndarray, thumbs: np.ndarray,
             keys: list[str]) -> dict:
    """Every model's fused (and stream) recall, and the references, over ``rows``: ``{name: {key: [per seed]}}``."""
    first = next(m for ms in models.values() for m in ms if m.net.structural)
    rows = np.sort(rows)  # the order of the frozen features and the thumbnails
    t = time.time()
    frozen = frozen_features(first.net, dm.image_loader(rows))
    print(f"  frozen features of {len(rows)} images: {time.time() - t:.0f} s", flush=True)
    assert np.array_equal(frozen["id"], rows)
    keyed = json.dumps(first.net.frozen_key(), sort_keys=True)
    results: dict = {}
    for title, ms in models.items():
        for m in ms:
            if json.dumps(m.net.frozen_key(), sort_keys=True) != keyed:
                raise SystemExit(f"{title}: a model on another Stage I; give the runs of one Stage I")
            for stream, desc in descriptors(m, frozen).items():
                name = title if stream == "fused" else f"{title} — {stream} stream"
                res = recall_of(desc, rows, gt)
                for k in keys:
                    results.setdefault(name, {}).setdefault(k, []).append(res.get(k, float("nan")))
    pooled = l2_rows(np.stack([pooled_map_descriptor(b) for b in frozen["bev"].astype(np.float32)]))
    for name, desc in (("thumbnail 32×18 (no training)", thumbs),
                       ("Stage I's maps pooled 3×10×10 (no training)", pooled)):
        res = recall_of(desc, rows, gt)
        results[name] = {k: [res.get(k, float("nan"))] for k in keys}
    return results


def table(results: dict, keys: list[str], titles: list[str]) -> str:
    lines = ["| | " + " | ".join(titles) + " |", "|---" * (len(titles) + 1) + "|"]
    for name, per in results.items():
        lines.append(f"| {name} | " + " | ".join(mean_std(per[k]) for k in keys) + " |")
    return "\n".join(lines)


def kitti_frames(root: str, sequences: list[str], size: tuple[int, int],
                 dm_kwargs: dict) -> tuple[KITTIOdometryDataModule, np.ndarray, np.ndarray]:
    dm = KITTIOdometryDataModule(root, sequences=sequences, transform=ResizeCrop(size), num_workers=0,
                                 batch_size=16, **dm_kwargs)
    dm.setup("test")
    rows = dm.rows("test")
    thumbs = l2_rows(np.stack([thumbnail_descriptor(cv2.imread(str(
        dm.sequences[int(dm.sequence_index[r])].image_path(int(dm.frame[r]))), cv2.IMREAD_GRAYSCALE))
        for r in rows]))
    return dm, rows, thumbs


@torch.no_grad()  # evaluation only; grad comes back when main returns
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", default="runs/tables3", help="make table3's run folders (TABLES)")
    p.add_argument("--seeds", type=int, nargs="+", default=[41, 42, 43])
    p.add_argument("--checkpoint", default="best.ckpt", help="the checkpoint file of each run (make table3's: best)")
    p.add_argument("--size", type=_common.parse_size, default=(352, 128), metavar="WxH",
                   help="the models' input (default 352x128, the town recipe's; the paper's is 704x256)")
    p.add_argument("--rows", nargs="+", default=[r for _, r in ROWS], help="run folder names (default: all four)")
    p.add_argument("--towns", nargs="+", default=[], metavar="LABEL=DATAROOT,INDEX",
                   help="towns to test on (their test splits), e.g. nuscenes-camera=data/synth,data/synth-index "
                        "kitti-camera=data/synth-kitticam,data/synth-kitticam-index")
    p.add_argument("--kitti", help="a `bev2pr synth --format kitti` folder")
    p.add_argument("--sequences", nargs="+", default=list(TABLE6_SEQUENCES))
    p.add_argument("--split-points", nargs="+", default=[], metavar="NN:FRAME",
                   help="split points other than BEVPlace's (a layout written with --split-points)")
    p.add_argument("--pitched", nargs="+", default=[], metavar="DEG=FOLDER",
                   help="the same sequence rendered with the camera pitched down by DEG (0: level)")
    p.add_argument("--pitch-sequence", default="06")
    p.add_argument("--json", help="write every number here")
    args = p.parse_args()
    models = load_models(Path(args.runs), args.seeds, args.rows, args.checkpoint)
    out: dict = {"seeds": args.seeds}
    splits = {"split_points": parse_sequence_values(args.split_points, "--split-points")}
    for item in args.towns:
        t = time.time()
        label, _, folders = item.partition("=")
        dataroot, _, index_dir = folders.partition(",")
        dm = VPRDataModule(dataroot=dataroot, index_dir=index_dir, transform=ResizeCrop(args.size),
                           num_workers=0, batch_size=16, load_images=True)
        dm.setup("test")
        rows = np.sort(dm.rows("test"))
        thumbs = thumbnails(dm, rows)
        keys = ["recall@1", "easy/recall@1", "semi_hard/recall@1", "hard/recall@1"]
        res = evaluate(models, dm, dm.retrieval_ground_truth(), rows, thumbs, keys)
        out.setdefault("towns", {})[label] = res
        print(f"\n## The town's test split, {label} ({len(rows)} images; {time.time() - t:.0f} s), R@1\n")
        print(table(res, keys, ["whole", "easy", "semi-hard", "hard"]))
    if args.kitti:
        t = time.time()
        dm, rows, thumbs = kitti_frames(args.kitti, args.sequences, args.size, splits)
        keys = [f"seq{s}/recall@1" for s in args.sequences] + ["mean/recall@1"]
        res = evaluate(models, dm, dm.retrieval_ground_truth(), rows, thumbs, keys)
        out["kitti"] = res
        out["kitti_protocol"] = dm.summary()
        print(f"\n## KITTI layout of another town ({time.time() - t:.0f} s), R@1 (R^E@1)\n\n{dm.summary()}\n")
        print(table(res, keys, [*args.sequences, "mean"]))
        print("| paper (real KITTI, trained on VPR-NuScenes) | | | | | |")
        for name, v in PAPER.items():
            print(f"| paper: {name} | " + " | ".join(f"{x:.1f}" for x in v) + " |")
    if args.pitched:
        per_pitch = {}
        for item in args.pitched:
            deg, _, folder = item.partition("=")
            dm, rows, thumbs = kitti_frames(folder, [args.pitch_sequence], args.size, splits)
            key = f"seq{args.pitch_sequence}/recall@1"
            per_pitch[deg] = evaluate({k: v for k, v in models.items() if v[0].net.structural}, dm,
                                      dm.retrieval_ground_truth(), rows, thumbs, [key])
        out["pitched"] = per_pitch
        names = list(next(iter(per_pitch.values())))
        print(f"\n## Sequence {args.pitch_sequence} with the camera pitched down, read as level, R@1\n")
        print("| | " + " | ".join(f"{d}°" for d in per_pitch) + " |\n" + "|---" * (len(per_pitch) + 1) + "|")
        for name in names:
            print(f"| {name} | " + " | ".join(mean_std(per_pitch[d][name][key]) for d in per_pitch) + " |")
    if args.json:
        write_text_atomic(Path(args.json), json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
