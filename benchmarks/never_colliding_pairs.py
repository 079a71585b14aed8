"""Which Panda + pen link pairs can never meet? (the list behind simulation.world.NEVER_COLLIDING_PAIRS)

    python benchmarks/never_colliding_pairs.py [--samples 20000] [--seed 1]

Samples uniform configurations inside the feasibility limits, and prints per checked link pair
(not adjacent, not touching by construction) the smallest pybullet mesh distance seen, up to
10 cm ("inf" = never within 10 cm). The same method as the MoveIt Setup Assistant's
"never in collision" matrix; pairs with "inf" may be skipped by the validator.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER, PandaModel  # noqa: E402
from trajectory_lib.planning.scene import SceneConfig  # noqa: E402
from trajectory_lib.simulation.validator import ValidationConfig, validation_session  # noqa: E402
from trajectory_lib.simulation.world import ALLOWED_SELF_PAIRS, NEVER_COLLIDING_PAIRS  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    import pybullet as pb

    with validation_session(PandaModel(), SceneConfig(), ValidationConfig()) as sim:
        cid, body = sim.world.client, sim.world.body
        shaped = [j for j in sorted(sim.world.link_name) if pb.getCollisionShapeData(body, j, physicsClientId=cid)]
        allowed = {frozenset((sim.world.link_index[a], sim.world.link_index[b])) for a, b in ALLOWED_SELF_PAIRS}
        parent = {j: pb.getJointInfo(body, j, physicsClientId=cid)[16] for j in shaped if j >= 0}
        pairs = [(a, b) for i, a in enumerate(shaped) for b in shaped[i + 1:]
                 if frozenset((a, b)) not in allowed and parent.get(b) != a and parent.get(a) != b]
        closest = {p: np.inf for p in pairs}
        t0 = time.perf_counter()
        q_all = np.random.default_rng(args.seed).uniform(FEASIBLE_LOWER, FEASIBLE_UPPER, (args.samples, 7))
        for q in q_all:
            sim.world.set_joints(q)
            for a, b in pairs:
                found = pb.getClosestPoints(body, body, 0.10, a, b, physicsClientId=cid)
                if found:
                    closest[(a, b)] = min(closest[(a, b)], min(c[8] for c in found))
        wall = time.perf_counter() - t0
    listed = {frozenset(p) for p in NEVER_COLLIDING_PAIRS}
    print(f"\n{args.samples} uniform configurations, {len(pairs)} link pairs, {wall:.1f} s\n")
    print(f"{'link a':18} {'link b':18} {'closest m':>10}  in NEVER_COLLIDING_PAIRS")
    for (a, b), d in sorted(closest.items(), key=lambda x: x[1]):
        na, nb = sim.world.link_name[a], sim.world.link_name[b]
        print(f"{na:18} {nb:18} {d:10.4f}  {'yes' if frozenset((na, nb)) in listed else ''}")


if __name__ == "__main__":
    main()
