"""Print the Go1 model's inertial parameters at a given lambda (paper Eq. 2): every body's mass, CoM and inertia,
the total mass, and the composite the SRB uses. Torch-free: numpy + mujoco only, so it starts fast.

`--json` prints one JSON object: {"lam", "total_mass", "mjcf", "bodies": {name: {"mass", "com" (body frame),
"inertia" (3x3 about the body's CoM, body frame)}}, "composite": {"mass", "com" (trunk frame), "inertia" (3x3 about
the composite CoM, trunk frame)}, "nominal_composite": {...}}: "composite" is the robot at this lambda lumped at the
home pose, "nominal_composite" the lambda = 1 robot's (the SRB body Eq. 2 interpolates toward).
"""

from __future__ import annotations

import argparse
import json
import math

from jobs.cli import UsageError


def _lam(text: str) -> float:
    try:
        lam = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--lam must be a number in (0, 1], got {text!r}") from None
    if not math.isfinite(lam) or not 0.0 < lam <= 1.0:
        raise argparse.ArgumentTypeError(f"--lam must be in (0, 1], got {text}")
    return lam


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--lam", type=_lam, default=1.0, help="homotopy parameter lambda in (0, 1] (default 1)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument(
        "--scale-armature", action="store_true", help="scale the leg joints' armature with lambda as well"
    )


def describe(lam: float, scale_armature: bool = False) -> dict:
    """The JSON object of `mhit model`, computed from the compiled model with Eq. 2 applied in place."""
    import numpy as np

    from mhit_core import homotopy
    from mhit_core.robot import go1

    model = homotopy.lam_model(lam, cfg=homotopy.HomotopyConfig(scale_armature=scale_armature))
    bodies = {}
    for name in go1.BODIES:
        b = model.body(name).id
        bodies[name] = {
            "mass": float(model.body_mass[b]),
            "com": model.body_ipos[b].tolist(),
            "inertia": homotopy.body_inertia_tensor(model, b).tolist(),
        }
    comp = homotopy.composite_of(model, homotopy.home_qpos(model))
    trunk = model.body(go1.TRUNK_BODY).id
    return {
        "lam": lam,
        "total_mass": float(np.asarray(model.body_subtreemass)[trunk]),
        "mjcf": str(go1.MJCF_PATH),
        "bodies": bodies,
        "composite": comp.to_dict(),
        # the Eq. 2 endpoint (the SRB's body): the lambda = 1 robot lumped at the home pose
        "nominal_composite": homotopy.nominal_composite().to_dict(),
    }


def _fmt(v: list[float]) -> str:
    return " ".join(f"{x:+.5f}" for x in v)


def run(args: argparse.Namespace) -> int:
    if not 0.0 < args.lam <= 1.0:  # argparse already checked; keep the contract if called directly
        raise UsageError(f"--lam must be in (0, 1], got {args.lam}")
    out = describe(args.lam, args.scale_armature)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"Go1 at lambda = {out['lam']:g}   total mass {out['total_mass']:.6f} kg   ({out['mjcf']})")
    print()
    header = f"{'body':<10} {'mass (kg)':>10}  {'CoM, body frame (m)':<30}  inertia about CoM (Ixx Iyy Izz Ixy Ixz Iyz, kg m^2)"
    print(header)
    print("-" * len(header))
    for name, b in out["bodies"].items():
        i = b["inertia"]
        flat = [i[0][0], i[1][1], i[2][2], i[0][1], i[0][2], i[1][2]]
        print(f"{name:<10} {b['mass']:>10.6f}  {_fmt(b['com']):<30}  {' '.join(f'{x:+.3e}' for x in flat)}")
    c = out["composite"]
    i = c["inertia"]
    flat = [i[0][0], i[1][1], i[2][2], i[0][1], i[0][2], i[1][2]]
    print("-" * len(header))
    print(
        f"{'composite':<10} {c['mass']:>10.6f}  {_fmt(c['com']):<30}  {' '.join(f'{x:+.3e}' for x in flat)}"
    )
    n = out["nominal_composite"]
    i = n["inertia"]
    flat = [i[0][0], i[1][1], i[2][2], i[0][1], i[0][2], i[1][2]]
    print(f"{'nominal':<10} {n['mass']:>10.6f}  {_fmt(n['com']):<30}  {' '.join(f'{x:+.3e}' for x in flat)}")
    print(
        "(composite: the robot at this lambda lumped at the home pose; nominal: the lambda = 1 robot's, the SRB"
    )
    print(" body of Eq. 2; CoM and inertia about it in the trunk frame)")
    return 0
