"""Check a Panda URDF's kinematic chain against the chain the impedance controller uses.

The controller's chain is built by pytorch-kinematics from our MJCF (``envs.robot.kinematics.build_chain``);
pytorch-kinematics reads URDFs as well. With the URDF of the Panda's description package (franka_description,
``panda_hand_tcp`` the TCP link), this compares the two TCP poses in the robot's base frame on random joint
configurations within the joint limits:

    python docs/examples/chain_from_urdf.py path/to/panda.urdf --end panda_hand_tcp
    python docs/examples/chain_from_urdf.py       # a URDF written from Franka's modified-DH table

Without a file it writes the URDF from the DH table that the MJCF is tested against
(``envs.robot.panda``). Note that pytorch-kinematics builds a URDF chain in float32, so the poses agree to
about 1e-7, not to the 1e-15 of the MJCF chain against MuJoCo.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch


def dh_urdf() -> str:
    """A URDF of the Panda arm from Franka's modified-DH table: ``panda_link0`` to ``panda_hand_tcp``.

    A modified-DH link ``RotX(alpha) TransX(a) RotZ(theta) TransZ(d)`` is a URDF joint whose origin is the
    translation ``(a, -d sin(alpha), d cos(alpha))`` and the roll ``alpha``, turning about its z axis.
    """
    from torchrl_residual.envs.robot import panda

    def joint(name, kind, parent, child, xyz, rpy, limits=None):
        xyz = " ".join(repr(float(v)) for v in xyz)
        rpy = " ".join(repr(float(v)) for v in rpy)
        extra = ""
        if kind == "revolute":
            lo, hi = limits
            extra = f'<axis xyz="0 0 1"/><limit lower="{lo!r}" upper="{hi!r}" effort="87" velocity="2.175"/>'
        return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="{xyz}" rpy="{rpy}"/>{extra}</joint>')  # fmt: skip

    links = [f"panda_link{i}" for i in range(9)] + ["panda_hand", "panda_hand_tcp"]
    parts = ['<robot name="panda">', *(f'<link name="{n}"/>' for n in links)]
    for i in range(7):
        alpha, a, d = panda.DH_ALPHA[i], panda.DH_A[i], panda.DH_D[i]
        xyz = (a, -d * math.sin(alpha), d * math.cos(alpha))
        limits = (float(panda.JOINT_POSITION_LOWER[i]), float(panda.JOINT_POSITION_UPPER[i]))
        parts.append(
            joint(f"panda_joint{i + 1}", "revolute", links[i], links[i + 1], xyz, (alpha, 0, 0), limits)
        )
    parts.append(
        joint("panda_joint8", "fixed", "panda_link7", "panda_link8", (0, 0, panda.FLANGE_D), (0, 0, 0))
    )
    parts.append(
        joint("panda_hand_joint", "fixed", "panda_link8", "panda_hand", (0, 0, 0), (0, 0, panda.HAND_YAW))
    )
    parts.append(
        joint("panda_tcp_joint", "fixed", "panda_hand", "panda_hand_tcp", (0, 0, panda.TCP_OFFSET), (0, 0, 0))
    )
    return "".join([*parts, "</robot>"])


def compare(urdf: str, end_link: str = "panda_hand_tcp", samples: int = 200, seed: int = 0) -> dict:
    """Largest TCP position (m) and rotation (rad) difference between the URDF's chain and ours."""
    from dm_control import mjcf

    from torchrl_residual import geometry as geo
    from torchrl_residual.envs.robot import panda
    from torchrl_residual.envs.robot.kinematics import build_chain
    from torchrl_residual.envs.scene.board import build_arena

    arena, _, _ = build_arena()
    ours = build_chain(mjcf.Physics.from_mjcf_model(arena.mjcf_model))  # base body to the TCP site
    theirs = pk.build_serial_chain_from_urdf(urdf, end_link).to(dtype=torch.float64)
    if len(theirs.get_joint_parameter_names()) != 7:
        raise ValueError(
            f"urdf: expected 7 joints up to {end_link!r}, got {theirs.get_joint_parameter_names()}"
        )
    rng = np.random.default_rng(seed)
    q = torch.from_numpy(rng.uniform(panda.JOINT_POSITION_LOWER, panda.JOINT_POSITION_UPPER, (samples, 7)))
    a = ours.forward_kinematics(q).get_matrix()  # [N, 4, 4] in the base frame
    b = theirs.forward_kinematics(q).get_matrix()
    position = (a[:, :3, 3] - b[:, :3, 3]).norm(dim=-1)  # [N]
    rotation = geo.quat_angle(geo.matrix_to_quat(a[:, :3, :3]), geo.matrix_to_quat(b[:, :3, :3]))  # [N]
    return {
        "samples": samples,
        "max_position_m": float(position.max()),
        "max_rotation_rad": float(rotation.max()),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("urdf", nargs="?", type=Path, help="a Panda URDF (default: one from the DH table)")
    parser.add_argument("--end", default="panda_hand_tcp", help="the URDF's TCP link")
    parser.add_argument("--samples", type=int, default=200)
    args = parser.parse_args(argv)
    if args.urdf is not None and not args.urdf.is_file():
        parser.error(f"urdf: no such file: {args.urdf}")
    if args.samples < 1:
        parser.error(f"--samples: expected a positive integer, got {args.samples}")
    urdf = dh_urdf() if args.urdf is None else args.urdf.read_text()
    result = compare(urdf, args.end, args.samples)
    print(
        f"{result['samples']} random configurations: TCP position differs by at most "
        f"{result['max_position_m']:.2e} m, rotation by at most {result['max_rotation_rad']:.2e} rad"
    )
    return result


if __name__ == "__main__":
    main()
