"""Throughput of the closed-loop world: a campaign of many attacks x environments at once.

Everything is in the loop: the leader's trajectory, radar and on-board sensors with AR(1)
noise, the V2V channel (10 Hz messages, latency, loss, receiver checks), every attack
mechanism of the taxonomy suite, the ACM, and the online metrics. Compilation is excluded
(a warm-up run first). As baselines measured in the same run, the bare CACC law stepped in
numpy over 1000 pairs (no sensors, no channel, no actuator), and, with the ``sumo`` extra,
SUMO's own CACC model through libsumo (:func:`sumo_cacc_baseline`).

    python bench/world.py [--minutes M] [--envs all]

The last line is ``vehicle-steps/s: N`` (controlled vehicles x control steps per second of
wall time, for the whole ``simulate`` call, setup included).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from raccon.attacks.spec import builtin_campaign
from raccon.evaluation.campaign import build_scenarios
from raccon.world.config import WorldConfig
from raccon.world.environments import parse_env_list
from raccon.world.simulation import simulate
from raccon.world.strategies import make_strategy


def numpy_cacc_baseline(pairs: int = 1000, steps: int = 3000) -> float:
    """Vehicle-steps/s of the bare CACC law with kinematic integration, numpy over pairs."""
    rng = np.random.default_rng(0)
    v_p = rng.uniform(10, 30, pairs)
    v_e = v_p.copy()
    gap = 1 + 0.55 * v_e
    a_p = np.zeros(pairs)
    dt = 0.01
    t0 = time.perf_counter()
    for _ in range(steps):
        a = 0.66 * a_p + 0.99 * (v_p - v_e) + 4.08 * (gap - 0.55 * v_e - 1.0)
        np.clip(a, -8.0, 2.5, out=a)
        gap += (v_p - v_e) * dt
        v_e += a * dt
    return pairs * steps / (time.perf_counter() - t0)


def sumo_cacc_baseline(followers: int = 100, seconds: float = 30.0) -> float | None:
    """Vehicle-steps/s of SUMO's own CACC model through libsumo (the ``sumo`` extra): a
    leader whose speed swings 20-30 m/s and ``followers`` CACC vehicles behind it on one
    lane, at raccon's 100 Hz, each follower's speed, acceleration and position read every
    step (what a co-simulation reads). None when libsumo is not installed."""
    try:
        import libsumo
        import sumo
    except ImportError:
        return None
    import math
    import subprocess
    import tempfile
    from pathlib import Path

    tmp = Path(tempfile.mkdtemp())
    net = tmp / "road.net.xml"
    subprocess.run([str(Path(sumo.SUMO_HOME) / "bin" / "netgenerate"), "--grid",
                    "--grid.x-number", "2", "--grid.y-number", "1", "--grid.x-length",
                    "100000", "--default.lanenumber", "1", "--default.speed", "40", "-o",
                    str(net)], check=True, capture_output=True)
    spacing = 25.0 * 0.55 + 5.0 + 2.0  # the CACC gap at 25 m/s, plus a car
    front = followers * spacing + 100.0
    lines = ['<vType id="lead" maxSpeed="40" accel="2.5" decel="8" sigma="0"/>',
             '<vType id="cacc" carFollowModel="CACC" maxSpeed="40" accel="2.5" decel="8" '
             'tau="0.55"/>', '<route id="r" edges="A0B0"/>',
             f'<vehicle id="lead" type="lead" route="r" depart="0" departPos="{front:.1f}" '
             'departSpeed="25"/>']
    lines += [f'<vehicle id="f{i}" type="cacc" route="r" depart="0" '
              f'departPos="{front - spacing * (i + 1):.1f}" departSpeed="25"/>'
              for i in range(followers)]
    routes = tmp / "cars.rou.xml"
    routes.write_text("<routes>\n" + "\n".join(lines) + "\n</routes>\n")
    libsumo.start(["sumo", "-n", str(net), "-r", str(routes), "--step-length", "0.01",
                   "--no-step-log", "--no-warnings"])
    ids = [f"f{i}" for i in range(followers)]
    steps = int(round(seconds / 0.01))
    libsumo.simulationStep()
    veh = libsumo.vehicle
    t0 = time.perf_counter()
    for k in range(steps):
        veh.setSpeed("lead", 25.0 + 5.0 * math.sin(2.0 * math.pi * k * 0.01 / 30.0))
        libsumo.simulationStep()
        for v in ids:
            veh.getSpeed(v), veh.getAcceleration(v), veh.getLanePosition(v)
    wall = time.perf_counter() - t0
    libsumo.close()
    return followers * steps / wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--envs", default="all")
    args = ap.parse_args()
    world = WorldConfig()
    campaign = builtin_campaign("taxonomy")
    envs = parse_env_list(args.envs)
    scenarios = build_scenarios(campaign, envs, seeds=[0])
    duration = args.minutes * 60.0
    simulate(scenarios[:4], make_strategy("naive_cacc"), world, 2.0)  # compile / load cache
    t0 = time.perf_counter()
    res = simulate(scenarios, make_strategy("naive_cacc"), world, duration)
    wall = time.perf_counter() - t0
    steps = float(res.metrics[:, 0].sum())  # steps actually simulated (collisions stop early)
    vehicle_steps = steps * (world.platoon_size - 1)
    base = numpy_cacc_baseline()
    rate = vehicle_steps / wall
    print(f"scenarios: {len(scenarios)} ({len(campaign.attacks)} attacks + benign "
          f"x {len(envs)} environments), {duration:.0f} s each at 100 Hz")
    print(f"wall time: {wall:.2f} s for {vehicle_steps:.3e} vehicle-steps")
    print(f"baseline (bare CACC law, numpy over 1000 pairs): {base:.3e} vehicle-steps/s")
    print(f"ratio world / bare-law baseline: {rate / base:.2f}")
    sumo_rate = sumo_cacc_baseline()
    if sumo_rate is None:
        print("SUMO baseline: libsumo not installed (pip install -e \".[sumo]\")")
    else:
        print(f"SUMO 1.x CACC through libsumo, 100 followers read every step: "
              f"{sumo_rate:.3e} vehicle-steps/s")
        print(f"ratio world / SUMO's CACC: {rate / sumo_rate:.1f}")
    print(f"vehicle-steps/s: {rate:.0f}")


if __name__ == "__main__":
    main()
