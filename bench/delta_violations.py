"""Where the bicycle's verified delta comes from: the failed rollouts with the highest V.

    python bench/delta_violations.py                          # the README quickstart's grid
    python bench/delta_violations.py --grids 21x21x11x21x7 31x31x11x31x7

delta(eps) is the V above which (almost) no verification rollout fails, so the failed rollouts
with the highest V set it. For each grid: ``compute_certificate`` (Ham-CA, unverified), the
30,000 rollouts its verification would run (seed 0, the safe action held one 50 ms control
period), the failures with V > 0 listed by V, and those rolled out again with the safe action
re-chosen every 10 ms and every 1 ms black-box step, and with the argmax over a 9 x 9 control
grid: if they still fail, the value is what is wrong there, not the policy's hold.
"""

from __future__ import annotations

import argparse

import _report
import numpy as np
import torch

SAMPLES = 30_000
TOP = 10


def one(grid: tuple[int, ...]) -> dict:
    import gymnasium as gym

    import safe_gym
    from reach.verify import rollout_costs
    from safe_gym.verification import VerifySettings, rollout_samples

    env = gym.make("safe_gym/Bicycle-v0")
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver(grid), verify=False, progress=False).bind(env)
    values, costs, _ = rollout_samples(cert, env, VerifySettings(SAMPLES, seed=0), progress=False)
    states = cert.problem.state_box.sample(SAMPLES, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    v, j = values.numpy(), costs.numpy()
    failed = np.flatnonzero((j <= 0) & (v > 0))
    failed = failed[np.argsort(-v[failed])]
    x = states[failed]
    again = {}
    for name, steps in (("10 ms", 10), ("1 ms", 1)):
        again[name] = int((rollout_costs(cert.binding.box, cert.problem, cert.policy, x, hold_steps=steps,
                                         batch_size=4096) <= 0).sum()) if len(x) else 0
    gridded = cert.with_policy("grid", nodes=9).bind(env)
    again["9 x 9 grid argmax"] = int((rollout_costs(gridded.binding.box, gridded.problem, gridded.policy, x,
                                                    hold_steps=50, batch_size=4096) <= 0).sum()) if len(x) else 0
    top = [{"V": float(v[i]), "J": float(j[i]), "state": [round(float(s), 3) for s in states[i]]}
           for i in failed[:TOP]]
    return {"grid": "x".join(map(str, grid)), "failed": int((j <= 0).sum()), "failed_above_0": len(failed),
            "still_failing": again, "top": top,
            "speed_of_failed_above_0": [float(s) for s in np.percentile(states[failed, 2].numpy(), [0, 50, 100])]
            if len(failed) else []}


def markdown(rows: list[dict], meta: dict) -> str:
    lines = ["## Where the bicycle's delta comes from: the failed rollouts with the highest V", "",
             f"`{meta['command']}` ({meta['machine']['cpu']}, {meta['machine']['torch_threads']} threads): "
             f"`compute_certificate(env, solver=GridSolver(...))` (Ham-CA), {SAMPLES:,} verification rollouts "
             "(seed 0, the safe action held 50 ms); the failures with V > 0 rolled out again with the safe action "
             "re-chosen more often, or from a 9 x 9 control grid's argmax.", ""]
    for r in rows:
        low, mid, high = r["speed_of_failed_above_0"] or (0, 0, 0)
        lines += [f"**{r['grid']}**: {r['failed']:,} failed rollouts, {r['failed_above_0']} of them from V > 0 "
                  f"(speed {low:.1f} / {mid:.1f} / {high:.1f} m/s: least, median, most); still failing: "
                  + ", ".join(f"{k} {n} of {r['failed_above_0']}" for k, n in r["still_failing"].items()) + ".", "",
                  "| V | J (min l) | state (px, py, v, phi, delta) |", "|---|---|---|"]
        lines += [f"| {t['V']:.3f} | {t['J']:.3f} | {t['state']} |" for t in r["top"]]
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", nargs="+", default=["21x21x11x21x7"])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = [one(tuple(int(n) for n in g.split("x"))) for g in args.grids]
    meta = dict(command=_report.command(), machine=_report.machine())
    _report.write("delta_violations", dict(meta, rows=rows), markdown(rows, meta))
    print(markdown(rows, meta))


if __name__ == "__main__":
    main()
