"""Render speed, frames per second end to end (render + HUD + H.264 encode), per quality level.

Uses a synthetic 9 s belly-flop record (``starship_mj.render.synthetic_flight``), so it needs no
solver. Run: ``python bench/render_speed.py [--width 1280 --height 720 --seconds 9 --camera tracking]``.
Target (docs/rendering.md): >= 30 frames/s at 1280x720 with quality "default" on a 2-core CPU
(llvmpipe) when the machine is otherwise idle.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import tempfile
import time

from starship_mj.render import QUALITY, RenderSettings, render_flight, synthetic_flight


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--seconds", type=float, default=9.0, help="flight duration, s")
    ap.add_argument("--camera", default="tracking")
    ap.add_argument("--quality", nargs="*", default=list(QUALITY))
    ap.add_argument("--keep", type=pathlib.Path, default=None, help="folder to keep the videos")
    args = ap.parse_args()
    flight = synthetic_flight(duration_s=args.seconds)
    print(
        f"{args.width}x{args.height}, camera {args.camera}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or pathlib.Path(tmp)
        for quality in args.quality:
            cpu0 = time.process_time()
            child0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            settings = RenderSettings(
                camera=args.camera,
                width=args.width,
                height=args.height,
                quality=quality,
                progress=False,
                hold_s=0.0,
            )
            res = render_flight(flight, folder / f"bench_{quality}.mp4", settings)
            cpu = (time.process_time() - cpu0) / res.frames * 1e3
            child1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            child = (child1.ru_utime + child1.ru_stime) - (child0.ru_utime + child0.ru_stime)
            child = child / res.frames * 1e3  # ffmpeg/x264 (and the GL probe), reaped by now
            size = res.mp4_path.stat().st_size / 1024
            print(
                f"{quality:8s} {res.render_fps:6.1f} frames/s  ({res.frames} frames in "
                f"{res.wall_s:5.1f} s; CPU/frame {cpu:5.1f} ms here + {child:5.1f} ms encoder; "
                f"backend {res.backend}, {size:7.0f} KiB; load {os.getloadavg()[0]:.2f})"
            )


if __name__ == "__main__":
    main()
