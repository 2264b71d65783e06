"""What a person waits for: rendering a segment's clip for the labelling page, per environment.

For each environment: a 50-step segment of random behaviour is rendered offscreen (every state, as
``labelling_server.render.render_clip``) at 240 px and laid out as one JPEG sprite sheet; prints
milliseconds per frame, seconds per clip and the sprite's size. One process, one core.

    MUJOCO_GL=egl python bench/labelling_render.py [--envs Hopper-v5,merge-v0,sweep-into-v3] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import labelling_server  # noqa: F401  (MUJOCO_GL=egl before mujoco is imported)
from labelling_server.render import render_clip, sprite_sheet
from simulation.segments import random_segments
from simulation.simulators import make_simulator


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--envs", default="Hopper-v5,Walker2d-v5,merge-v0,sweep-into-v3")
    parser.add_argument("--length", type=int, default=50)
    parser.add_argument("--size", type=int, default=240)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print("| env | frames | ms/frame (render) | s/clip (render + JPEG) | sprite KB |")
    print("|---|---|---|---|---|")
    for env_id in args.envs.split(","):
        segment = max(random_segments(env_id, 4, args.length, seed=0), key=len)
        sim = make_simulator(env_id, render_size=args.size)
        render_clip(sim, segment.start, segment.actions[:1])  # the first render opens the GL context
        best_render, best_total, size, frames = float("inf"), float("inf"), 0, 0
        for _ in range(args.repeats):
            started = time.perf_counter()
            rendered = render_clip(sim, segment.start, segment.actions)
            rendered_s = time.perf_counter() - started
            sprite = sprite_sheet(rendered)
            total_s = time.perf_counter() - started
            best_render, best_total = min(best_render, rendered_s), min(best_total, total_s)
            size, frames = len(sprite.jpeg), sprite.frames
        sim.close()
        print(f"| {env_id} | {frames} | {best_render / frames * 1e3:.1f} | {best_total:.2f} | {size / 1024:.0f} |")


if __name__ == "__main__":
    main()
