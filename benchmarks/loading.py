"""Image loading for training: samples per second without and with the on-disk cache of resized images.

    python benchmarks/loading.py [--dataroot D --version V] [--workers 0 2] [--limit 200]

Without ``--dataroot`` a small synthetic world at nuScenes' 1600×900 is generated first (a minute).
Each sample is a CAM_FRONT JPEG decoded, resized and cropped to 704×256 (uint8), through a
DataLoader over the evaluation dataset; the cache stores the 704×256 result as a lossless PNG. A second table
sets the cache's PNG beside the JPEG (quality 95) that cache version 1 stored: bytes per image, decode time, and
how far the JPEG's pixels are from the transform's.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import _common
import cv2
import numpy as np
from torch.utils.data import DataLoader

from bev2pr.data.datasets import EvalImages, FrontCameraImages
from bev2pr.data.reading import read_front_camera
from bev2pr.data.transforms import ResizeCrop


def rate(ds, workers: int, batch: int = 16) -> float:
    loader = DataLoader(ds, batch_size=batch, num_workers=workers, pin_memory=False)
    n, seconds = _common.timed_result(lambda: sum(len(b["id"]) for b in loader))
    return n / seconds


def main() -> None:
    ap = _common.argument_parser(__doc__, dataroot=None)  # none: a small synthetic world, generated first
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--limit", type=int, default=200)
    args = ap.parse_args()
    # The world and the caches are the benchmark's own: removed when it ends, also on an error or Ctrl-C.
    with tempfile.TemporaryDirectory(prefix="bev2pr-loading-") as folder:
        tmp = Path(folder)
        root = args.dataroot
        if root is None:
            from bev2pr.synth import WorldConfig, generate_world

            root = generate_world(tmp / "world", WorldConfig(scenes=5, frames_per_scene=40, image_size=(1600, 900)))
        samples = read_front_camera(root, args.version)
        rows = np.arange(min(args.limit, len(samples)))
        print(f"{len(rows)} samples of {samples.width[0]}x{samples.height[0]} → 704x256")
        print(f"{'workers':<9}{'no cache':>12}{'cache cold':>12}{'cache warm':>12}{'warm/none':>11}")
        for w in args.workers:
            plain = rate(EvalImages(rows, FrontCameraImages(samples, ResizeCrop())), w)
            cache = tmp / f"cache{w}"
            cold = rate(EvalImages(rows, FrontCameraImages(samples, ResizeCrop(), cache)), w)
            warm = rate(EvalImages(rows, FrontCameraImages(samples, ResizeCrop(), cache)), w)
            print(f"{w:<9}{plain:>12.1f}{cold:>12.1f}{warm:>12.1f}{warm / plain:>11.2f}")
        print("(samples per second)")
        formats(FrontCameraImages(samples, ResizeCrop(), tmp / "cache0"), rows)


def formats(images: FrontCameraImages, rows: np.ndarray) -> None:
    """The warm cache's PNGs against JPEG quality 95 of the same pixels (cache version 1): size, decode, error."""
    pngs = [images.cache_path(int(i)).read_bytes() for i in rows]
    pixels = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in pngs]
    jpegs = [cv2.imencode(".jpg", p, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes() for p in pixels]

    def decode_ms(blobs: list[bytes]) -> float:
        t = time.perf_counter()
        for b in blobs:
            cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
        return 1000 * (time.perf_counter() - t) / len(blobs)

    png_ms, jpeg_ms = decode_ms(pngs), decode_ms(jpegs)
    err = np.mean([np.abs(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR).astype(int) - p).mean()
                   for j, p in zip(jpegs, pixels)])
    kb = [np.mean([len(b) for b in blobs]) / 1024 for blobs in (pngs, jpegs)]
    print(f"\n{'cache format':<26}{'KiB/image':>11}{'decode ms':>11}{'mean |Δpixel|':>15}")
    print(f"{'PNG level 1 (v2, now)':<26}{kb[0]:>11.1f}{png_ms:>11.2f}{0.0:>15.2f}")
    print(f"{'JPEG quality 95 (v1)':<26}{kb[1]:>11.1f}{jpeg_ms:>11.2f}{err:>15.2f}")
    print(f"PNG / JPEG: size {kb[0] / kb[1]:.2f}×, decode {png_ms / jpeg_ms:.2f}×")


if __name__ == "__main__":
    main()
