"""IK benchmark: rigd's solver against ikpy on the shipped arms, same targets, same run.

For each arm, ``--count`` targets are the FK of uniformly random joints within the limits (so
every target is reachable): the full 6-D pose for the 6-DoF arm, position + approach direction
(tool z axis) for the 4-DoF OpenManipulator-X. Both solvers get the same chain — ikpy's is built
from the URDF that :meth:`rigd.kinematics.ArmModel.to_urdf` writes — and start from the same
cold seed (the middle of the joint limits). rigd additionally runs warm, seeded with the true
joints plus noise, which is how the charge cycle calls it (the current joints are known).

Residuals are measured by rigd's FK on the returned joints, for both solvers. "ok" counts a
solution within the limits and within the tolerance (strict: 1e-6 m and 1e-5 rad, as the tests
demand; loose: 1 mm and 1°).

Run: ``python bench/ik.py [--count 2000] [--seed 0] [--no-ikpy]``. Needs ``pip install ikpy``.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigd.geometry import rotation_angle
from rigd.kinematics import ArmModel, IKOptions, Task, default_task, load_arm_file, solve_ik

CONFIG = Path(__file__).resolve().parents[1] / "config"
STRICT = (1e-6, 1e-5)
LOOSE = (1e-3, math.radians(1.0))


@dataclass
class Row:
    solver: str
    arm: str
    task: str
    perr: np.ndarray  # m
    oerr: np.ndarray  # rad
    in_limits: np.ndarray  # bool
    times: np.ndarray  # s

    def ok(self, tol: tuple[float, float]) -> float:
        good = self.in_limits & (self.perr <= tol[0]) & (self.oerr <= tol[1])
        return float(np.mean(good))


def task_errors(model: ArmModel, q: np.ndarray, T: np.ndarray, task: Task) -> tuple[float, float]:
    """Position (m) and controlled orientation (rad) error of joints ``q`` against target ``T``."""
    Tq = model.fk(q)
    perr = float(np.linalg.norm(Tq[:3, 3] - T[:3, 3]))
    if task is Task.POSE:
        oerr = float(rotation_angle(Tq[:3, :3], T[:3, :3]))
    else:
        cz = float(Tq[:3, 2] @ T[:3, 2])
        oerr = math.atan2(float(np.linalg.norm(np.cross(Tq[:3, 2], T[:3, 2]))), cz)
    return perr, oerr


def run_solver(
    name: str,
    model: ArmModel,
    targets: np.ndarray,
    task: Task,
    solve: Callable[[int, np.ndarray], np.ndarray],
) -> Row:
    n = len(targets)
    perr = np.empty(n)
    oerr = np.empty(n)
    inl = np.empty(n, dtype=bool)
    times = np.empty(n)
    for i, T in enumerate(targets):
        t0 = time.perf_counter()
        q = solve(i, T)
        times[i] = time.perf_counter() - t0
        perr[i], oerr[i] = task_errors(model, q, T, task)
        inl[i] = model.within_limits(q, tol=1e-9)
    return Row(name, model.name, task.value, perr, oerr, inl, times)


def ikpy_solver(model: ArmModel, task: Task) -> Callable[[int, np.ndarray], np.ndarray]:
    """An ikpy chain of ``model`` (via its URDF) and a solve function using it."""
    from ikpy.chain import Chain

    urdf = model.to_urdf(base_link="arm_base", tip_link="tool")
    with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as fh:
        fh.write(urdf)
        path = fh.name
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ikpy warns about the fixed tool link being inactive
            chain = Chain.from_urdf_file(
                path,
                base_elements=["arm_base"],
                active_links_mask=[False] + [True] * model.dof + [False],
                name=model.name,
            )
    finally:
        Path(path).unlink()
    if len(chain.links) != model.dof + 2:
        raise SystemExit(f"ikpy built {len(chain.links)} links for {model.dof} joints")
    centre = 0.5 * (model.lower + model.upper)
    init = np.concatenate([[0.0], centre, [0.0]])
    # Sanity: the two chains agree on FK.
    qt = model.random_q(np.random.default_rng(1))
    T_ik = chain.forward_kinematics(np.concatenate([[0.0], qt, [0.0]]))
    if not np.allclose(T_ik, model.fk(qt), atol=1e-9):
        raise SystemExit("ikpy's chain disagrees with rigd's FK; the comparison would be void")

    def solve(_i: int, T: np.ndarray) -> np.ndarray:
        if task is Task.POSE:
            full = chain.inverse_kinematics(
                T[:3, 3], T[:3, :3], orientation_mode="all", initial_position=init
            )
        else:
            full = chain.inverse_kinematics(
                T[:3, 3], T[:3, 2], orientation_mode="Z", initial_position=init
            )
        return np.asarray(full[1:-1], dtype=np.float64)

    return solve


def pct(x: np.ndarray, p: float) -> float:
    return float(np.percentile(x, p))


def print_table(rows: list[Row], count: int) -> None:
    head = (
        f"{'arm':<20} {'task':<18} {'solver':<12} {'ok strict':>9} {'ok 1mm/1°':>9} "
        f"{'pos med':>9} {'pos p99':>9} {'ori med':>9} {'ori p99':>9} {'t med':>8} {'t p99':>8}"
    )
    units = (
        f"{'':<20} {'':<18} {'':<12} {'%':>9} {'%':>9} "
        f"{'mm':>9} {'mm':>9} {'deg':>9} {'deg':>9} {'ms':>8} {'ms':>8}"
    )
    print(f"IK benchmark: {count} random reachable targets per arm (FK of random joints)")
    print("strict = 1e-6 m and 1e-5 rad; residuals measured by rigd FK on the returned joints")
    print(head)
    print(units)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r.arm:<20} {r.task:<18} {r.solver:<12} {100 * r.ok(STRICT):>9.2f} "
            f"{100 * r.ok(LOOSE):>9.2f} "
            f"{1e3 * pct(r.perr, 50):>9.2e} {1e3 * pct(r.perr, 99):>9.2e} "
            f"{math.degrees(pct(r.oerr, 50)):>9.2e} {math.degrees(pct(r.oerr, 99)):>9.2e} "
            f"{1e3 * pct(r.times, 50):>8.2f} {1e3 * pct(r.times, 99):>8.2f}"
        )
    outside = [r for r in rows if not r.in_limits.all()]
    for r in outside:
        bad = int((~r.in_limits).sum())
        print(f"note: {r.solver} returned {bad} solutions outside the limits ({r.arm})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=2000, help="targets per arm (default 2000)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the targets")
    ap.add_argument("--no-ikpy", action="store_true", help="skip ikpy")
    ap.add_argument(
        "--warm-noise-rad", type=float, default=0.1, help="noise on the warm start (default 0.1)"
    )
    args = ap.parse_args(argv)
    if args.count < 1:
        ap.error("--count must be >= 1")

    rows: list[Row] = []
    opts = IKOptions()
    for fname in ("arm_6dof.toml", "arm_omx.toml"):
        model = load_arm_file(CONFIG / fname)
        task = default_task(model)
        rng = np.random.default_rng(args.seed)
        Q = model.random_q(rng, args.count)
        targets = model.fk_batch(Q)
        warm = model.clip(Q + rng.normal(scale=args.warm_noise_rad, size=Q.shape))
        centre = 0.5 * (model.lower + model.upper)

        def cold(
            _i: int, T: np.ndarray, model: ArmModel = model, c: np.ndarray = centre
        ) -> np.ndarray:
            return solve_ik(model, T, c, options=opts).q

        def hot(i: int, T: np.ndarray, model: ArmModel = model, w: np.ndarray = warm) -> np.ndarray:
            return solve_ik(model, T, w[i], options=opts).q

        print(f"… {model.name}: rigd cold", file=sys.stderr)
        rows.append(run_solver("rigd cold", model, targets, task, cold))
        print(f"… {model.name}: rigd warm", file=sys.stderr)
        rows.append(run_solver("rigd warm", model, targets, task, hot))
        if not args.no_ikpy:
            print(f"… {model.name}: ikpy", file=sys.stderr)
            rows.append(run_solver("ikpy", model, targets, task, ikpy_solver(model, task)))
    print_table(rows, args.count)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
