"""Command line: `python -m certgym scene --env acrobot --size 100 --out scene.png`.

Holds the `scene` command, which saves a PNG of a built-in environment's composed scene and
its entity layers at a given image size and state. Without `--out` the picture goes to the
working directory (`scene_<env>_<size>px.png`), never into the repository's tracked
`results/`. The state must be finite numbers, one per state variable. (Verification,
training and benchmarks are Hydra apps under verify/ and train/.)
"""

from __future__ import annotations

import argparse
import math
import sys

from certgym.apps import BUILTIN_STATE_NAMES, AppError
from certgym.apps.config import _builtin_name

# A representative state per environment (Gymnasium's state vector order).
EXAMPLE_STATE = {
    "cartpole": [0.6, 0.0, 0.15, 0.0],
    "pendulum": [0.785, 0.0],
    "acrobot": [0.82, 0.5, 0.0, 0.0],
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m certgym")
    sub = parser.add_subparsers(dest="command", required=True)
    sc = sub.add_parser("scene", help="save a PNG of a scene and its entity layers")
    sc.add_argument("--env", required=True, help="cartpole, pendulum, acrobot (or a Gymnasium id)")
    sc.add_argument("--size", type=int, default=100, help="image side in pixels (8 to 4096)")
    sc.add_argument("--state", type=float, nargs="+", help="the state vector (default: an example)")
    sc.add_argument("--out", default=None, help="PNG path (default: ./scene_<env>_<size>px.png)")
    args = parser.parse_args(argv)
    try:
        # CHECKS (before torch is imported)
        name = _builtin_name(args.env)
        names = BUILTIN_STATE_NAMES[name]
        state = args.state if args.state is not None else EXAMPLE_STATE[name]
        if len(state) != len(names):
            raise ValueError(
                f"--state needs {len(names)} numbers {names} for {name}, got {len(state)}"
            )
        bad = [f"{n}={v}" for n, v in zip(names, state, strict=True) if not math.isfinite(v)]
        if bad:
            raise ValueError(f"--state must be finite numbers, got {', '.join(bad)}")
        out = args.out or f"scene_{name}_{args.size}px.png"
        # DRAW
        from certgym.plotting import save_figure, scene_figure
        from certgym.scene.builtin import make_scene

        scene = make_scene(name, args.size)
        path = save_figure(scene_figure(scene, state), out)
    except (AppError, ValueError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # --out in a folder that cannot be made or written
        print(f"error: cannot write --out {args.out}: {err}", file=sys.stderr)
        return 2
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
