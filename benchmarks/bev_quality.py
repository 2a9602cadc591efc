"""Stage I quality on the default synthetic town: train for a fixed CPU budget, report IoU on the test scenes.

    python benchmarks/bev_quality.py [--dataroot data/synth --index data/synth-index] [--minutes 20]
                                     [--size 352x128] [--no-ground-prior] [--seed 0] [--save CKPT] [--resume CKPT]
                                     [--augment JSON]

Without the town it is generated first (``bev2pr synth``, about two minutes). Next to the model's IoU the
same run reports the floor any model must beat: the mean ground-truth map of the training samples,
thresholded at its best value per class on the test split. These are the synthetic town's numbers: they
say that Stage I learns, not how it does on real roads.
"""
from __future__ import annotations

import json
from pathlib import Path

import _common
import lightning as L
import numpy as np
import torch

from bev2pr.bev import BEVPretrainModule, DepthBins
from bev2pr.data import BEVPretrainDataModule, IndexConfig, ResizeCrop
from bev2pr.data.datasets import BEVPretrainDataset
from bev2pr.geometry import CLASSES


def iou(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-class IoU over all cells of ``(N, C, H, W)`` boolean maps."""
    inter = (pred & gt).sum(axis=(0, 2, 3))
    union = (pred | gt).sum(axis=(0, 2, 3))
    return inter / np.maximum(union, 1)


def floor_iou(dm: BEVPretrainDataModule) -> np.ndarray:
    """IoU of the mean training map thresholded at its best value per class (a model that ignores the image)."""
    train = np.stack([dm.train_set[k]["gt"].numpy() for k in range(len(dm.train_set))]).astype(np.float32)
    test = np.stack([dm.test_set[k]["gt"].numpy() for k in range(len(dm.test_set))]).astype(bool)
    mean = train.mean(axis=0)
    best = np.zeros(len(CLASSES))
    for c in range(len(CLASSES)):
        for t in np.unique(np.round(mean[c], 3))[::-1][:200]:
            pred = np.broadcast_to(mean[c] >= t, test[:, c].shape)
            best[c] = max(best[c], iou(pred[:, None], test[:, c:c + 1])[0])
    return best


def main() -> None:
    ap = _common.argument_parser(__doc__, "dataroot", "index", "cache")
    ap.add_argument("--minutes", type=float, default=20.0)
    _common.add_common_arguments(ap, "batch", size="352x128")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--no-ground-prior", action="store_true")
    ap.add_argument("--context", type=int, default=64)
    ap.add_argument("--upsample", type=int, default=2, help="frustum_upsample")
    ap.add_argument("--encoder", default="32,64,128")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--depth-step", type=float, default=1.0, help="spacing of the depth bins, m")
    ap.add_argument("--channels-last", action="store_true", help="run the convolutions in NHWC (faster on CPU)")
    ap.add_argument("--augment", type=json.loads, help="training image augmentation, ImageAugment fields as JSON, "
                    "e.g. '{\"scale\": [0.9, 1.1], \"flip\": 0.5, \"brightness\": 0.5}'")
    _common.add_common_arguments(ap, "seed", "val_fraction", "threads")
    ap.add_argument("--save", help="write the trained module's checkpoint here")
    ap.add_argument("--resume", help="continue a checkpoint written by --save (same model options) until --minutes "
                                     "of training in all")
    ap.add_argument("--pictures", help="write pictures of a few test samples into this folder")
    args = _common.apply_common_arguments(ap.parse_args())
    if not (Path(args.dataroot) / "v1.0-trainval").is_dir():
        from bev2pr.synth import generate_world

        generate_world(args.dataroot)
    w, h = args.size
    dm = BEVPretrainDataModule(args.dataroot, index_dir=args.index, index=IndexConfig(), transform=ResizeCrop((w, h)),
                               batch_size=args.batch, num_workers=args.workers, pin_memory=False,
                               cache_dir=args.cache, augment=args.augment, seed=args.seed,
                               val_fraction=args.val_fraction)
    dm.setup("fit")
    L.seed_everything(args.seed, verbose=False)
    module = BEVPretrainModule(dm.bev_grid, ground_prior=not args.no_ground_prior, context_channels=args.context,
                               depth=DepthBins(4.0, 45.0, args.depth_step),
                               encoder_channels=[int(v) for v in args.encoder.split(",")], lr=args.lr, pictures=0,
                               frustum_upsample=args.upsample, channels_last=args.channels_last)
    trainer = L.Trainer(max_time={"minutes": args.minutes}, max_epochs=1000, logger=False, enable_checkpointing=False,
                        num_sanity_val_steps=0, check_val_every_n_epoch=1000, enable_model_summary=False)
    _, seconds = _common.timed_result(lambda: trainer.fit(module, datamodule=dm, ckpt_path=args.resume,
                                                          weights_only=False))
    minutes = seconds / 60
    seen = trainer.global_step * args.batch
    res = trainer.test(module, datamodule=dm, verbose=False)[0]
    model_iou = np.array([res[f"test/iou/{c}"] for c in CLASSES])
    # The same model on the images it trained on, not augmented: how much of the test gap is memory.
    seen_set = BEVPretrainDataset(dm.train_set.rows, dm.images, dm.train_set.gt)
    res = trainer.validate(module, dataloaders=torch.utils.data.DataLoader(seen_set, batch_size=args.batch),
                           verbose=False)[0]
    train_iou = np.array([res[f"val/iou/{c}"] for c in CLASSES])
    if args.save:
        trainer.save_checkpoint(args.save)
    if args.pictures:
        import cv2

        module.eval()
        batch = torch.utils.data.default_collate([dm.test_set[k] for k in range(0, len(dm.test_set), 47)])
        with torch.no_grad():
            pics = module.pictures(batch, module(batch).sigmoid())
        Path(args.pictures).mkdir(parents=True, exist_ok=True)
        for k, pic in enumerate(pics):
            cv2.imwrite(str(Path(args.pictures) / f"sample{k}.png"), pic[..., ::-1])
    floor = floor_iou(dm)
    print(f"\nStage I on the synthetic town (test split, {len(dm.test_set)} samples) — synthetic-town numbers, "
          f"not real roads")
    print(f"input {w}x{h}, ground prior {'off' if args.no_ground_prior else 'on'}, frustum x{args.upsample}, "
          f"depth step {args.depth_step:g} m, {'NHWC' if args.channels_last else 'NCHW'}, "
          f"{minutes:.1f} min on "
          f"{args.threads} threads, {trainer.current_epoch} epochs, {seen} images ({seen / minutes / 60:.1f} img/s)")
    print(f"{'':<28}" + "".join(f"{c:>16}" for c in CLASSES) + f"{'mean':>10}")
    print(f"{'floor (mean training map)':<28}" + "".join(f"{v:>16.3f}" for v in floor) + f"{floor.mean():>10.3f}")
    print(f"{'CameraToBEV':<28}" + "".join(f"{v:>16.3f}" for v in model_iou) + f"{model_iou.mean():>10.3f}")
    print(f"{'  on its training samples':<28}" + "".join(f"{v:>16.3f}" for v in train_iou)
          + f"{train_iou.mean():>10.3f}")


if __name__ == "__main__":
    main()
