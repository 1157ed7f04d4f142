"""The calibrated default's false positives and power on the eight robots of ``galilai_envs.robots``.

Per robot and seed: ``GalilAIDetector()`` with its defaults (its statistic, its training values
placed by outcome, the conditional guarantee) with ``--probes`` calibration probes (default: the
detector's own 158) and no held-out check, fitted by ``fit(dist)`` on a ``TaskDistribution`` of the robot's seen factor
over its pane's range; then its verdict on test envs drawn per fifth of that range, as
``bench_power.py`` draws them (its ``cases``): ``--n-id`` in-distribution envs per fifth and
``--repeats`` envs per fifth for the unseen factor shifted by -50%, -25%, +25% and +50% of its
unit (its nominal value, or for a factor whose nominal value is 0 the unit named in ``PANES``).

The panes are those of the shipped quick sweeps ``<robot>-<unseen>-<seen>-quick``. Every probe
statistic and every test env's verdict is stored (one JSON line each, resumable: a finished
group is never run again), with how far the experiments move the robot (``motion``: the largest
displacement of the bodies named in ``MOTION_BODIES`` over the learned experiment's plans on the
nominal env, and the share of plans after which a Humanoid's torso is below 1 m, fallen).

    python benchmarks/bench_robots.py --out docs/results/robots/robots-25.jsonl --seeds 0 1
    python benchmarks/bench_robots.py --report docs/results/robots/robots-25.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import bench_power  # benchmarks/, the script's own directory
import gymnasium as gym
import mujoco
import numpy as np
from bench_power import FIFTHS, _done, cases
from bench_verdict import clopper_pearson

import galilai_envs  # noqa: F401
from galilai_detect import GalilAIDetector
from galilai_detect.galilai.planner import expand_plan
from galilai_envs import TaskDistribution

G = 9.81
MASS_RANGE = (0.2, 2.0)
#: robot -> (seen factor, its range, {unseen factor: (nominal, the unit a shift of 1.0 is)}): the quick panes'
PANES = {
    "Ant": ("mass", MASS_RANGE, {"gravity": (-G, G)}),
    "Humanoid": ("mass", MASS_RANGE, {"gravity": (-G, G)}),
    "HumanoidStandup": ("mass", MASS_RANGE, {"gravity": (-G, G)}),
    "Swimmer": ("mass", MASS_RANGE, {"gravity_x": (0.0, G)}),  # nominal 0: a shift of 25% is 0.25 g
    "Reacher": ("mass", MASS_RANGE, {"damping": (1.0, 1.0)}),
    "Pusher": ("mass", MASS_RANGE, {"object_mass": (1.0, 1.0)}),
    "InvertedPendulum": ("mass", MASS_RANGE, {"gravity": (-G, G)}),
    "InvertedDoublePendulum": ("mass", MASS_RANGE, {"gravity": (-G, G)}),
    # not a shipped pane: Pusher's arm damping, beside the object mass its experiments never reach
    "Pusher/damping": ("mass", MASS_RANGE, {"damping": (1.0, 1.0)}),
}
#: robot -> the bodies whose displacement under the experiments says whether they move anything
MOTION_BODIES = {"Reacher": ("fingertip",), "Pusher": ("tips_arm", "object"), "Humanoid": ("torso",),
                 "HumanoidStandup": ("torso",), "Ant": ("torso",), "Swimmer": ("torso",),
                 "InvertedPendulum": ("cart",), "InvertedDoublePendulum": ("cart", "pole2")}


def env_id(pane: str) -> str:
    """The env of a pane named by its robot (``"Pusher"``) or by robot and unseen factor (``"Pusher/damping"``)."""
    return f"GalilAI/{pane.split('/')[0]}-v0"


def pane_key(robot: str) -> str:
    """The pane's key in ``bench_power.PANES``, so that its ``cases`` draws this robot's test envs."""
    key = f"robot-{robot}"
    bench_power.PANES.setdefault(key, PANES[robot])
    return key


def motion(det: GalilAIDetector, robot: str) -> dict:
    """How far the views' plans (the experiments the default statistic compares) move the named bodies
    of the nominal env, each plan from the experiments' start at rest (raw MuJoCo steps)."""
    views = det.fitted.views
    plans = expand_plan(views.plans, det.fitted.experiment.hold)  # (plans, frames, action dim)
    out: dict = {"plans": int(plans.shape[0]), "frames": int(plans.shape[1])}
    env = gym.make(env_id(robot)).unwrapped
    model, data = env.model, env.data
    low, high = env.action_space.low, env.action_space.high
    names = MOTION_BODIES[robot.split("/")[0]]
    moved: dict[str, list[float]] = {n: [] for n in names}
    fallen = 0
    limited = [j for j in range(model.njnt) if model.jnt_limited[j] and model.jnt_type[j] in (2, 3)]  # slide, hinge
    at_limit = np.zeros(len(limited))  # frames at which each limited joint is within 2% of its range's ends
    for plan in plans:
        mujoco.mj_resetData(model, data)
        if getattr(env, "experiment_qpos", None) is not None:
            data.qpos[:] = env.experiment_qpos(model)
        mujoco.mj_forward(model, data)
        start = {n: data.body(n).xpos.copy() for n in names}
        far = dict.fromkeys(names, 0.0)
        for action in plan:
            data.ctrl[:] = np.clip(action, low, high)
            mujoco.mj_step(model, data, nstep=env.frame_skip)
            for n in names:
                far[n] = max(far[n], float(np.linalg.norm(data.body(n).xpos - start[n])))
            for i, j in enumerate(limited):
                lo, hi = model.jnt_range[j]
                q = data.qpos[model.jnt_qposadr[j]]
                at_limit[i] += min(q - lo, hi - q) < 0.02 * (hi - lo)
        for n in names:
            moved[n].append(far[n])
        fallen += robot == "Humanoid" and bool(data.body("torso").xpos[2] < 1.0)  # the env's healthy range: 1-2 m
    env.close()
    out["max_displacement_m"] = {n: {"median": float(np.median(v)), "max": float(np.max(v))} for n, v in moved.items()}
    if robot == "Humanoid":
        out["fallen_share"] = fallen / len(plans)
    out["at_limit_share"] = {model.joint(j).name: float(at_limit[i] / plans.shape[0] / plans.shape[1])
                             for i, j in enumerate(limited)}
    return out


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    for seed in args.seeds:  # every robot at a seed before the next seed: a cut run still covers every robot
        for robot in args.robots:
            group = (robot, seed, args.probes, args.n_id, args.repeats)
            if group in done:
                continue
            seen, (lo, hi), _ = PANES[robot]
            dist = TaskDistribution(env_id(robot), {seen: (lo, hi)})
            det = GalilAIDetector(n_probes=args.probes, n_check=0, progress=False)
            t0 = time.perf_counter()
            det.fit(dist, seed=seed)
            fit_time = time.perf_counter() - t0
            assert det.calibration is not None
            lines = [{"group": group, "kind": "probes", "statistics": list(det.calibration.probe_statistics),
                      "fit_time": fit_time, "axes": det.grid_axes, "load": os.getloadavg()}]
            t0 = time.perf_counter()
            for case in cases(pane_key(robot), args.n_id, args.repeats, seed):
                d = det.detect(gym.make(env_id(robot), do=case["do"]))
                lines.append({"group": group, **case, "score": d.score, "flagged": bool(d.is_ootd),
                              "p_value": d.info.get("p_value")})
            detect_time = (time.perf_counter() - t0) / (len(lines) - 1)
            moves = motion(det, robot)
            lines.append({"group": group, "done": True, "detect_time": detect_time, "motion": moves,
                          "load": os.getloadavg()})
            with out.open("a") as f:  # a group lands whole or not at all
                f.write("".join(json.dumps(line) + "\n" for line in lines))
            print(f"{robot} seed {seed}: fit {fit_time:.1f}s ({args.probes} probes), detection {detect_time:.2f}s, "
                  f"load {tuple(round(x, 2) for x in os.getloadavg())}", flush=True)


def describe_motion(m: dict) -> str:
    moved = ", ".join(f"{b} {v['median']:.3f} m (max {v['max']:.3f})" for b, v in m["max_displacement_m"].items())
    extra = f", fallen after {100 * m['fallen_share']:.0f}% of plans" if "fallen_share" in m else ""
    limits = {j: v for j, v in m.get("at_limit_share", {}).items() if v >= 0.05}
    if limits:
        extra += "; at a joint limit in " + ", ".join(f"{100 * v:.0f}% of frames ({j})" for j, v in limits.items())
    return f"experiments ({m['plans']} plans x {m['frames']} frames) move {moved} (median, max over plans){extra}"


def motion_only(robots: list[str], seeds: list[int], probes: int) -> None:
    """Fit and print how far the experiments move each robot (with the joint-limit shares), nothing else."""
    for seed in seeds:
        for robot in robots:
            seen, rng, _ = PANES[robot]
            det = GalilAIDetector(n_probes=probes, n_check=0, progress=False).fit(
                TaskDistribution(env_id(robot), {seen: rng}), seed=seed)
            print(f"{robot} seed {seed}: {describe_motion(motion(det, robot))}", flush=True)


def _rate(k: int, n: int) -> str:
    if n == 0:
        return "-"
    lo, hi = clopper_pearson(k, n)
    return f"{k}/{n} {k / n:.2f} [{lo:.2f},{hi:.2f}]"


def tallies(rows: list[dict]) -> dict[str, tuple[int, int]]:
    """'fp', '25%', '50%' -> (flagged, envs) over ``rows`` (test rows of one robot)."""
    out = {}
    for name, keep in (("fp", lambda r: r["kind"] == "id"), ("25%", lambda r: abs(r["rel"]) == 0.25),
                       ("50%", lambda r: abs(r["rel"]) == 0.5)):
        picked = [r for r in rows if keep(r)]
        out[name] = (sum(r["flagged"] for r in picked), len(picked))
    return out


#: pane -> its shipped quick sweep (none: a measurement beside it)
QUICK = {"Ant": "ant-gravity-mass-quick", "Humanoid": "humanoid-gravity-mass-quick",
         "HumanoidStandup": "humanoidstandup-gravity-mass-quick", "Swimmer": "swimmer-gravity_x-mass-quick",
         "Reacher": "reacher-damping-mass-quick", "Pusher": "pusher-object_mass-mass-quick",
         "InvertedPendulum": "invertedpendulum-gravity-mass-quick",
         "InvertedDoublePendulum": "inverteddoublependulum-gravity-mass-quick"}


def markdown(paths: list[Path]) -> None:
    """One Markdown table row per pane: robot, quick pane, seeds, false positives, 25% and 50% detection."""
    rows = [json.loads(line) for p in paths for line in p.read_text().splitlines()]
    done = {tuple(r["group"]) for r in rows if r.get("done")}
    for pane in [p for p in PANES if any(g[0] == p for g in done)]:
        groups = {g for g in done if g[0] == pane}
        tests = [r for r in rows if tuple(r["group"]) in groups and r.get("kind") in ("id", "shift")]
        meta = [r for r in rows if tuple(r["group"]) in groups and r.get("kind") == "probes"]
        t = tallies(tests)
        seen, _, unseen = PANES[pane]
        name = f"`{QUICK[pane]}`" if pane in QUICK else f"({next(iter(unseen))} vs {seen}, no shipped pane)"
        print(f"| {pane.split('/')[0]} | {name} | {len(groups)} | " + " | ".join(_rate(*t[k]) for k in ("fp", "25%", "50%"))
              + f" | {np.mean([m['fit_time'] for m in meta]):.0f} |")


def report(paths: list[Path]) -> None:
    rows = [json.loads(line) for p in paths for line in p.read_text().splitlines()]
    done = {tuple(r["group"]) for r in rows if r.get("done")}
    rows = [r for r in rows if tuple(r["group"]) in done]
    print(f"load average now {tuple(round(x, 2) for x in os.getloadavg())}; alpha 0.05 (conditional, delta 0.1)")
    print("columns: k/n rate [exact 95% CI]; per fifth of the seen range, lowest first, then pooled\n")
    for robot in [r for r in PANES if any(g[0] == r for g in done)]:
        groups = sorted(g for g in done if g[0] == robot)
        seen, (lo, hi), unseen = PANES[robot]
        (factor, (nominal, unit)), = unseen.items()
        meta = [r for r in rows if tuple(r["group"]) in groups and r.get("kind") == "probes"]
        ends = [r for r in rows if tuple(r["group"]) in groups and r.get("done")]
        tests = [r for r in rows if tuple(r["group"]) in groups and r.get("kind") in ("id", "shift")]
        loads = [m["load"][0] for m in meta] + [e["load"][0] for e in ends]
        print(f"== {robot}: {factor} unseen (nominal {nominal:g}, a 25% shift is {0.25 * unit:g}) vs {seen} seen "
              f"{lo:g}-{hi:g}; seeds {sorted({g[1] for g in groups})}, {groups[0][2]} probes, {groups[0][3]} "
              f"in-distribution and {groups[0][4]} per shift per fifth")
        print(f"   fit {np.mean([m['fit_time'] for m in meta]):.0f}s, detection "
              f"{np.mean([e['detect_time'] for e in ends]):.2f}s (means); 1-min load during the runs "
              f"{min(loads):.1f}-{max(loads):.1f}")
        for name in ("fp", "25%", "50%"):
            per = [tallies([r for r in tests if r["fifth"] == f])[name] for f in range(FIFTHS)]
            pooled = tallies(tests)[name]
            label = {"fp": "false pos.", "25%": "shift 25%", "50%": "shift 50%"}[name]
            print(f"   {label:11s} " + " | ".join(f"{k}/{n}" for k, n in per) + f" | pooled {_rate(*pooled)}")
        shifted = [r for r in tests if r["kind"] == "shift"]
        by_value = {v: tallies([r for r in shifted if r["do"][factor] == v])
                    for v in sorted({r["do"][factor] for r in shifted})}
        print(f"   by {factor}: " + ", ".join(f"{v:g} {max(t['25%'][0], t['50%'][0])}/{max(t['25%'][1], t['50%'][1])}"
                                           for v, t in by_value.items()))
        for e in ends:
            print(f"   seed {e['group'][1]}: {describe_motion(e['motion'])}")
        print()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", nargs="+", default=list(PANES), choices=list(PANES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--n-id", type=int, default=4, help="in-distribution test envs per fifth")
    parser.add_argument("--repeats", type=int, default=1, help="envs per fifth per shift")
    parser.add_argument("--probes", type=int, default=158,
                        help="calibration probes per fit (the default detector's count at alpha 0.05; under the "
                             "conditional guarantee 59 makes the largest probe statistic the threshold)")
    parser.add_argument("--out", default="docs/results/robots/robots-25.jsonl")  # a report pools a file's groups
    parser.add_argument("--report", nargs="+", default=None, help="only print the report of JSON-lines files")
    parser.add_argument("--markdown", action="store_true", help="with --report: the docs page's table rows")
    parser.add_argument("--motion", action="store_true", help="only fit and print how far the experiments move")
    a = parser.parse_args()
    if a.report:
        (markdown if a.markdown else report)([Path(p) for p in a.report])
    elif a.motion:
        motion_only(a.robots, a.seeds, a.probes)
    else:
        run(a)
        report([Path(a.out)])
