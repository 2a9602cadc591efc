"""Renderer throughput of the synthetic town: images per second at 800x450 and 1600x900, per condition.

    python benchmarks/synth.py [--frames 8] [--seed 0] [--sizes 800x450 1600x900]

One process, one core's worth of work per image (``bev2pr synth`` renders with one process per core).
Also prints the time to build the town and its ground raster, paid once per world.
"""
from __future__ import annotations

import _common
import numpy as np

from bev2pr.protocol import CONDITIONS
from bev2pr.synth import Renderer, build_town, plan_scenes, scaled_intrinsics
from bev2pr.synth.generate import camera_for
from bev2pr.synth.nuscenes_format import CAM_MOUNT, camera_mount_rotation


def main() -> None:
    ap = _common.argument_parser(__doc__)
    ap.add_argument("--frames", type=int, default=8, help="poses per size and condition (default: %(default)s)")
    ap.add_argument("--sizes", type=_common.parse_size, nargs="+", default=[(800, 450), (1600, 900)],
                    metavar="WxH", help="image sizes (default: 800x450 1600x900, the default town's and nuScenes')")
    _common.add_common_arguments(ap, "seed")
    args = ap.parse_args()

    def town_and_renderer():
        town = build_town(args.seed)
        return town, Renderer(town)

    (town, renderer), setup = _common.timed_result(town_and_renderer)
    plans = plan_scenes(town, 24, args.seed)
    poses = [(p.positions[f], p.headings[f]) for p in plans[: args.frames] for f in (0,)]
    mount = camera_mount_rotation(1.2)
    print(f"town + ground raster: {setup:.2f} s; {len(poses)} poses per cell")
    print(f"{'size':<10}" + "".join(f"{c:>12}" for c in CONDITIONS) + f"{'mean img/s':>12}")
    for size in args.sizes:
        K = scaled_intrinsics(*size)
        rates = []
        for cond in CONDITIONS:
            cams = [camera_for(xy, h, mount, CAM_MOUNT, K, size) for xy, h in poses]
            renderer.render(cams[0], cond, heading=poses[0][1])  # warm-up (ray cache)

            def render_all(cams=cams, cond=cond):
                for cam, (_, h) in zip(cams, poses):
                    renderer.render(cam, cond, seed=1, heading=h)

            rates.append(len(cams) / _common.timed(render_all, warmup=0, repeats=1))
        print(f"{size[0]}x{size[1]:<6}" + "".join(f"{r:>12.2f}" for r in rates) + f"{np.mean(rates):>12.2f}")


if __name__ == "__main__":
    main()
