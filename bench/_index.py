"""bench/RESULTS.md as an index: one line per benchmark page (bench/results/<name>.md), its
headline figure read from the page's JSON. Rebuilt by every benchmark that writes a page, or by
hand: ``python bench/_index.py``."""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _pct(x: float) -> str:
    return f"{x:.2f} %"


def _quadruped(d: dict) -> str:
    nn = d.get("ham-nn", {})
    text = f"Ham-NN mu {_pct(nn['mu_0.01'])} / {_pct(nn['mu_0.001'])}" if "mu_0.01" in nn else ""
    rows = d.get("filter", {})
    filtered = next((r for k, r in rows.items() if k.startswith("filtered")), None)
    if filtered is not None:
        text += (f"; filtered {filtered['failures']} failures, {filtered['goal_rate']:.0%} goals"
                 f" (unfiltered {rows['unfiltered']['failures']}, {rows['unfiltered']['goal_rate']:.0%})")
    return text


def _training(d: dict) -> str:
    parts = []
    for r in d["rows"]:
        fails = sum(r["train_failures"])
        parts.append(f"{r['system']} {r['algo']} {r['recipe']}: {fails:,} failures, goals {r['mean_goal_rate']:.2f}"
                     + (f", {r['time_ratio']:.2f}x" if r["recipe"] != "unfiltered" else ""))
    return f"{d['steps']:,} steps: " + "; ".join(parts)


def _filter(d: dict) -> str:
    b = d["bicycle"]["random"]
    over = d["overhead"]
    others = ", ".join(f"{name} {d[name]['rows'][0]['failures']}" for name in ("car", "pendulum", "mountain_car")
                       if name in d)
    return (f"bicycle random: {b[0]['failures']} failures unfiltered, {b[1]['failures']} filtered of "
            f"{b[1]['episodes']:,}; filtered elsewhere: {others}; {over['pass_through']['us']:.0f} us a step passing, "
            f"{over['intervening']['us']:.0f} us intervening")


def _car(d: dict) -> str:
    return "; ".join(f"{m} mu {_pct(d[m]['joint']['mu_0.01'])} / {_pct(d[m]['joint']['mu_0.001'])}"
                     for m in ("ham-nn", "ham-ca") if m in d and "joint" in d[m])


def _scaling(d: dict) -> str:
    def ratio(rows):
        one, two = (next(r for r in rows if r["workers"] == w) for w in (1, 2))
        return two["per_s"] / one["per_s"]
    runs = d["rollouts"] if isinstance(d["rollouts"][0], list) else [d["rollouts"]]
    same = all(r["same"] for r in [*sum(runs, []), *d["labels"]])
    return ("2 Ray workers against one: rollouts " + ", ".join(f"{ratio(rows):.2f}x (N = {rows[0]['n']:,})"
                                                             for rows in runs)
            + f", labels {ratio(d['labels']):.2f}x; the same delta and dataset as in process: "
            + ("yes" if same else "NO"))


def _table_one(d: dict) -> str:
    return "; ".join(f"{r['name']} {_pct(r['mu']['0.01'])} / {_pct(r['mu']['0.001'])}" for r in d["rows"])


HEADLINES = {
    "blackbox_throughput": lambda d: f"{max(r['queries_per_s'] for r in d['rows']):.2g} queries/s at best",
    "grid_solver": lambda d: f"{d['ratio']:.3f}x hj_reachability's time ({d['hj_reachability']['seconds']:,.0f} s)",
    "filter": _filter,
    "bicycle_table": lambda d: f"Ham-NN MSE {d['ham-nn']['mse']:.2g}, FP {d['ham-nn']['fp']:g} % "
                               f"(paper {d['paper']['ham-nn']['mse']:g}, {d['paper']['ham-nn']['fp']:g} %)",
    "deepreach_bicycle": lambda d: "MSE " + ", ".join(f"{r['mse']:.2g}" for r in d["rows"].values())
                                   + f" (target {d['target_mse']:g})",
    "car_table": _car,
    "scaling": _scaling,
    "delta_samples": lambda d: "; ".join(
        f"{g['grid']}: " + ", ".join(f"{r['delta']['0.001']:.3f} at N = {r['n']:,}" for r in g["rows"])
        for g in d["grids"]),
    "pursuit_liveness": lambda d: "; ".join(
        f"delta {r['threshold']:.3f}, {r['label']}: {r['failures']} failures, {r['goal_rate']:.0%} goals"
        for r in d["rows"]),
    "quadruped_throughput": lambda d: ", ".join(f"{r['per_s_best']:.0f}/s with {r['workers']} worker(s)"
                                                for r in d["rows"]),
    "grid_boundaries": lambda d: "; ".join(f"{k}: MSE {r['mse']:.2g}" for k, r in d["rows"].items()),
    "quadruped_falls": lambda d: ", ".join(f"{Path(r['policy']).stem} {r['falls']} of {r['draws']:,}"
                                           for r in d["rows"]),
    "reliability": lambda d: f"{d['probes']['handled']} of {d['probes']['tried']} probes handled; "
                             f"{sum(r['loads'] in ('old', 'new') for r in d['kill_points'])} of "
                             f"{len(d['kill_points'])} kill points loadable",
    "delta_grid": lambda d: "delta(1e-3) " + ", ".join(f"{r['delta']:.3f} at {r['grid']}, {r['control_dt'] * 1e3:g} ms"
                                                      for r in d["rows"]),
    "delta_violations": lambda d: "; ".join(f"{r['grid']}: highest failing V {r['top'][0]['V']:.3f}, "
                                            f"{r['still_failing']['1 ms']} of {r['failed_above_0']} still fail "
                                            "re-chosen every 1 ms" for r in d["rows"] if r["top"]),
    "quadruped_table": lambda d: "; ".join(f"{m} mu {_pct(d[m]['mu_0.01'])} / {_pct(d[m]['mu_0.001'])}"
                                           for m in d["paper"] if m in d),
    "parking": lambda d: f"{d['throughput']['policy_step']['queries_per_s']:,.0f} queries/s; random: "
                         f"{d['rows'][0]['failures']} crashes unfiltered, {d['rows'][1]['failures']} filtered",
}


def headline(name: str, data: dict) -> str:
    """The page's headline figure, from its JSON; '' where none is defined or it cannot be read."""
    fn = HEADLINES.get(name) or (_training if name.startswith("training") else
                                 _table_one if name.startswith("table_one") else
                                 _quadruped if name.startswith("quadruped") else None)
    try:
        return fn(data) if fn else ""
    except (KeyError, IndexError, TypeError, ValueError):  # an older page's JSON: no headline, not a crash
        return ""


def title(page: Path) -> str:
    for line in page.read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("#").strip()
    return page.stem


def rebuild() -> str:
    """RESULTS.md: one line per page, newest benchmarks' figures as their JSON holds them."""
    lines = ["# Benchmark results", "",
             "One page per benchmark, written by it beside its JSON (`bench/results/<name>.md`, `.json`): the "
             "command, the machine, the sizes, the tables, the plots. The headline of each is read from its JSON.",
             ""]
    for page in sorted(RESULTS.glob("*.md")):
        data = json.loads(page.with_suffix(".json").read_text()) if page.with_suffix(".json").exists() else {}
        figure = headline(page.stem, data)
        lines.append(f"- [{title(page)}](results/{page.name})" + (f": {figure}" if figure else ""))
    text = "\n".join(lines) + "\n"
    (RESULTS.parent / "RESULTS.md").write_text(text)
    return text


if __name__ == "__main__":
    print(rebuild())
