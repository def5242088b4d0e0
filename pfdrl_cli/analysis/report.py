"""Build the compare report (Table 1, Figs 2-4) from compact results files alone.

`build_report(results)` returns a JSON-ready dict; `write_report(report, out)` writes report.json,
report.md and curves.csv; `write_figures(results, report, out)` draws the PNG figures (extra
[plot]). Definitions are in docs/compare.md.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from pfdrl_cli.analysis import metrics as mt
from pfdrl_cli.analysis.grid import RunResult

BASELINES = ("maddpg", "f-maddpg")


def reference() -> dict[str, Any]:
    return json.loads((resources.files("pfdrl_cli") / "data" / "reference" / "paper.json").read_text())


def _pf_label(labels: list[str]) -> str | None:
    """Table 1's PF-MADDPG: the default alpha (0.7) run, else alpha 0.7 of a sweep, else any."""
    for cand in ("pf-maddpg", "pf-maddpg-a0.7"):
        if cand in labels:
            return cand
    pf = [lb for lb in labels if lb.startswith("pf-maddpg")]
    return pf[0] if pf else None


def _group_stats(runs: list[RunResult], convergence: str, target: float | None) -> dict[str, Any]:
    curves = [r.curve for r in runs]
    T = min(len(c) for c in curves)
    curves = [c[:T] for c in curves]
    final = np.array([mt.final_return(c) for c in curves])
    if convergence == "threshold" and target is not None:
        conv = [mt.threshold_episode(c, target) for c in curves]
    else:
        conv = [mt.convergence_episode(c).episode for c in curves]
    k = max(1, int(round(T * 0.1)))
    per_uav = np.array([r.returns[:T][-k:].mean(axis=0) for r in runs])  # [S, N]
    has_local = all(r.local_return is not None for r in runs)
    local = np.array([r.local_return[:T][-k:].mean(axis=0) for r in runs  # type: ignore[index]
                      ]) if has_local else None  # [S, N]
    rate = np.array([r.avg_rate_bps[:T][-k:].mean() for r in runs])
    energy = np.array([r.energy_j[:T][-k:].sum(axis=1).mean() for r in runs])
    viol = np.array([r.violations[:T][-k:].sum(axis=1).mean() for r in runs])
    blocks = np.array([mt.block_means(c) for c in curves])  # [S, P]
    conv_vals = np.array([c for c in conv if c is not None], dtype=np.float64)
    out: dict[str, Any] = {
        "seeds": [r.cell.seed for r in runs],
        "episodes": T,
        "final_return": mt.summarize(final),
        "final_return_per_seed": final.tolist(),
        "convergence_episode": mt.summarize(conv_vals) if len(conv_vals) else {"n": 0},
        "convergence_per_seed": conv,
        "per_uav_return": per_uav.mean(axis=0).tolist(),
        "per_uav_return_per_seed": per_uav.tolist(),
        "per_uav_local_return": None if local is None else local.mean(axis=0).tolist(),
        "per_uav_local_return_per_seed": None if local is None else local.tolist(),
        "avg_rate_bps": mt.summarize(rate),
        "energy_j": mt.summarize(energy),
        "violations": mt.summarize(viol),
        "curve_blocks": {"mean": blocks.mean(0).tolist(), "min": blocks.min(0).tolist(), "max": blocks.max(0).tolist()},
        "wall_s": float(sum(r.wall_s for r in runs)),
        "algo": runs[0].cell.algo,
        "alpha": runs[0].cell.alpha,
    }
    traces = [np.asarray(r.alpha_trace, dtype=np.float64) for r in runs if r.alpha_trace is not None]
    if traces:  # apf-maddpg: alpha_n [T, N] per seed
        out["alpha_final"] = np.mean([t[-1] for t in traces], axis=0).tolist()
        out["alpha_blocks"] = _alpha_blocks(traces)
    return out


def _alpha_blocks(traces: list[np.ndarray]) -> dict[str, list[float]]:
    """The learned alpha (mean over agents and seeds, and its min / max over them) at 10 points."""
    T = min(len(t) for t in traces)
    at = sorted({0, T - 1, *range(max(T // 10 - 1, 0), T, max(T // 10, 1))})
    stack = np.stack([t[:T] for t in traces])  # [seeds, T, N]
    return {"episode": at, "mean": stack[:, at].mean((0, 2)).tolist(), "min": stack[:, at].min((0, 2)).tolist(),
            "max": stack[:, at].max((0, 2)).tolist()}


def _pair(new: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    fn, fb = np.array(new["final_return_per_seed"]), np.array(base["final_return_per_seed"])
    g, lo, hi = mt.gain_ci(fn, fb, "return")
    # A seed that never converges within the budget counts as converging at the budget T: a
    # lower bound on its T_conv (right-censored), so dropping it cannot make an algorithm that
    # often fails to converge look fast. The gain is then a bound, in the direction of the censoring.
    cn, cb = _censored(new), _censored(base)
    res: dict[str, Any] = {
        "return_gain": g, "return_gain_ci": [lo, hi],
        "probability_of_improvement": mt.probability_of_improvement(fn, fb),
        "converged_seeds": [_converged(new), _converged(base)],
    }
    if len(cn) and len(cb) and cn.mean() > 0:
        cg, clo, chi = mt.gain_ci(cn, cb, "convergence")
        res.update(convergence_gain=cg, convergence_gain_ci=[clo, chi])
    else:
        res.update(convergence_gain=None, convergence_gain_ci=None)
    un, ub = np.array(new["per_uav_return_per_seed"]), np.array(base["per_uav_return_per_seed"])
    res["per_uav_return_gain"] = [mt.return_gain(float(un[:, n].mean()), float(ub[:, n].mean()))
                                  for n in range(un.shape[1])]
    res["per_uav_return_gain_ci"] = [list(mt.gain_ci(un[:, n], ub[:, n], "return")[1:]) for n in range(un.shape[1])]
    res["per_uav_local_return_gain"] = res["per_uav_local_return_gain_ci"] = None
    if new["per_uav_local_return_per_seed"] is not None and base["per_uav_local_return_per_seed"] is not None:
        ln, lb = np.array(new["per_uav_local_return_per_seed"]), np.array(base["per_uav_local_return_per_seed"])
        res["per_uav_local_return_gain"] = [mt.return_gain(float(ln[:, n].mean()), float(lb[:, n].mean()))
                                            for n in range(ln.shape[1])]
        res["per_uav_local_return_gain_ci"] = [list(mt.gain_ci(ln[:, n], lb[:, n], "return")[1:])
                                               for n in range(ln.shape[1])]
    return res


def _censored(st: dict[str, Any]) -> np.ndarray:
    """Per-seed T_conv with seeds that never converged set to the budget (episodes)."""
    return np.array([st["episodes"] if c is None else c for c in st["convergence_per_seed"]], dtype=np.float64)


def _converged(st: dict[str, Any]) -> int:
    return sum(c is not None for c in st["convergence_per_seed"])


def _sweep_alpha(label: str, st: dict[str, Any], labels: list[str]) -> float | None:
    """The alpha of a pf-maddpg group in an alpha sweep; plain `pf-maddpg` runs used the default."""
    if label.startswith("pf-maddpg-a"):
        return float(st["alpha"])
    if label == "pf-maddpg" and any(lb.startswith("pf-maddpg-a") for lb in labels) and "pf-maddpg-a0.7" not in labels:
        from pfdrl_cli.learn.config import LearnerConfig

        return LearnerConfig().alpha
    return None


def build_report(results: list[RunResult], convergence: str = "relative") -> dict[str, Any]:
    by_sc: dict[str, dict[str, list[RunResult]]] = defaultdict(lambda: defaultdict(list))
    for r in results:
        by_sc[r.cell.scenario_label][r.cell.label].append(r)
    ref = reference()
    scenarios: dict[str, Any] = {}
    for sc_label, groups in sorted(by_sc.items()):
        for runs in groups.values():
            runs.sort(key=lambda r: r.cell.seed)
        target = None
        if convergence == "threshold":  # the lowest final level that every algorithm reaches
            target = min(float(np.mean([mt.final_return(r.curve) for r in runs])) for runs in groups.values())
        stats = {label: _group_stats(runs, convergence, target) for label, runs in sorted(groups.items())}
        labels = list(stats)
        pf = _pf_label(labels)
        vs_maddpg = {lb: _pair(stats[lb], stats["maddpg"]) for lb in labels if lb != "maddpg" and "maddpg" in stats}
        table1 = {}
        if pf is not None:  # PF-MADDPG against MADDPG is already in vs_maddpg (same pair, same bootstrap)
            for base in BASELINES:
                if base in stats:
                    table1[base] = vs_maddpg[pf] if base == "maddpg" else _pair(stats[pf], stats[base])
        pairs = {f"{a} vs {b}": {"probability_of_improvement": mt.probability_of_improvement(
            np.array(stats[a]["final_return_per_seed"]), np.array(stats[b]["final_return_per_seed"])),
            "return_gain": mt.return_gain(stats[a]["final_return"]["mean"], stats[b]["final_return"]["mean"])}
            for a in labels for b in labels if a != b}
        sweep_alphas = {lb: _sweep_alpha(lb, stats[lb], labels) for lb in labels}
        alpha_sweep = {str(a): {**stats[lb]["final_return"], "label": lb} for lb, a in sweep_alphas.items()
                       if a is not None}
        users = results_users(groups)
        scenarios[sc_label] = {
            "users": users,
            "pf_label": pf,
            "convergence_target": target,
            "algorithms": stats,
            "table1": table1,
            "pairs": pairs,
            "alpha_sweep": alpha_sweep,
            "vs_maddpg": vs_maddpg,
            "paper_table1": ref["table1"].get(str(users)) if users is not None else None,
        }
    return {"convergence": convergence, "scenarios": scenarios, "reference": ref,
            "runs": len(results), "wall_s": float(sum(r.wall_s for r in results))}


def results_users(groups: dict[str, list[RunResult]]) -> int | None:
    for runs in groups.values():
        for r in runs:
            if r.cell.users is not None:
                return int(r.cell.users)
            sc = r.cell.scenario
            if sc.startswith("paper-") and sc[6:].isdigit():
                return int(sc[6:])
    return None


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:+.1f}%"


def _ci(ci: list[float] | None) -> str:
    return "" if not ci else f" [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]"


def render_markdown(report: dict[str, Any], command: str = "", wall_s: float | None = None) -> str:
    lines = ["# pfdrl compare report", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    if wall_s is not None:
        lines += [f"Wall time: {wall_s:.1f} s (training time summed over runs: {report['wall_s']:.1f} s)", ""]
    lines += ["Definitions (docs/compare.md): average return = mean episode return per UAV over the last 10% of "
              "episodes; T_conv = first episode of the first 10-episode block from which the curve stays past 90% "
              f"of its rise and whose tail stays within ±5% (`--convergence {report['convergence']}`); return gain = "
              "(R_pf - R_base)/|R_base|; convergence-rate gain = T_base/T_pf - 1; 95% percentile-bootstrap CIs over "
              "seeds; P(improvement) = Mann-Whitney U / (n m).", ""]
    for sc_label, s in report["scenarios"].items():
        lines += [f"## {sc_label}" + (f" ({s['users']} users)" if s["users"] else ""), ""]
        lines += ["| algorithm | seeds | average return (95% CI) | IQM | T_conv (converged) | objective 6a (Mbit/s) "
                  "| violations/episode |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for label, st in s["algorithms"].items():
            fr, ce = st["final_return"], st["convergence_episode"]
            conv = f"{ce['mean']:.0f} ({ce['n']}/{len(st['seeds'])})" if ce.get("n") else f"- (0/{len(st['seeds'])})"
            lines.append(f"| {label} | {fr['n']} | {fr['mean']:.2f} [{fr['ci_low']:.2f}, {fr['ci_high']:.2f}] | "
                         f"{fr['iqm']:.2f} | {conv} | {st['avg_rate_bps']['mean'] / 1e6:.3f} | "
                         f"{st['violations']['mean']:.1f} |")
        lines.append("")
        if s["table1"]:
            paper = s.get("paper_table1") or {}
            lines += [f"Table 1 layout: {s['pf_label']} against each baseline (paper's numbers alongside).", "",
                      "| baseline | return gain [95% CI] | paper | convergence-rate gain [95% CI] | paper "
                      "| P(improvement) |", "| --- | --- | --- | --- | --- | --- |"]
            for base, p in s["table1"].items():
                pp = paper.get(base, {})
                lines.append(f"| {base} | {_pct(p['return_gain'])}{_ci(p['return_gain_ci'])} | "
                             f"{_pct(pp.get('return_gain'))} | {_pct(p['convergence_gain'])}"
                             f"{_ci(p['convergence_gain_ci'])} | {_pct(pp.get('convergence_gain'))} | "
                             f"{p['probability_of_improvement']:.2f} |")
            lines.append("")
            if "maddpg" in s["table1"]:
                t = s["table1"]["maddpg"]
                lines += ["Per-UAV return gain over MADDPG (Fig. 3; the paper: 13-18%). Eq 7 pays every UAV the team "
                          "mean, so the returns differ only by each UAV's own penalties; the local return splits the "
                          "same reward by who earned it (docs/compare.md):", "",
                          "| UAV | return gain [95% CI] | local return gain [95% CI] |", "| --- | --- | --- |"]
                local, local_ci = t.get("per_uav_local_return_gain"), t.get("per_uav_local_return_gain_ci")
                for n, x in enumerate(t["per_uav_return_gain"]):
                    loc = "n/a (slots not logged)" if local is None else f"{_pct(local[n])}{_ci(local_ci[n])}"
                    lines.append(f"| {n} | {_pct(x)}{_ci(t['per_uav_return_gain_ci'][n])} | {loc} |")
                lines.append("")
        if s.get("vs_maddpg"):
            lines += ["Every algorithm against MADDPG:", "",
                      "| algorithm | return gain [95% CI] | convergence-rate gain [95% CI] | P(improvement) |",
                      "| --- | --- | --- | --- |"]
            for label, p in s["vs_maddpg"].items():
                lines.append(f"| {label} | {_pct(p['return_gain'])}{_ci(p['return_gain_ci'])} | "
                             f"{_pct(p['convergence_gain'])}{_ci(p['convergence_gain_ci'])} | "
                             f"{p['probability_of_improvement']:.2f} |")
            lines.append("")
        if s["alpha_sweep"]:
            lines += ["Alpha sweep (Fig. 4; the paper's best: 0.7):", "",
                      "| alpha (L:G) | runs | seeds | average return [95% CI] | gain over MADDPG [95% CI] |",
                      "| --- | --- | --- | --- | --- |"]
            for a, fr in sorted(s["alpha_sweep"].items(), key=lambda kv: float(kv[0])):
                ratio = f"{round(10 * float(a))}:{10 - round(10 * float(a))}"
                p = s.get("vs_maddpg", {}).get(fr["label"])
                gain = "n/a" if p is None else f"{_pct(p['return_gain'])}{_ci(p['return_gain_ci'])}"
                lines.append(f"| {a} ({ratio}) | {fr['label']} | {fr['n']} | {fr['mean']:.2f} "
                             f"[{fr['ci_low']:.2f}, {fr['ci_high']:.2f}] | {gain} |")
            lines.append("")
        learned = {lb: st for lb, st in s["algorithms"].items() if st.get("alpha_blocks")}
        for label, st in learned.items():
            ab = st["alpha_blocks"]
            lines += [f"Learned alpha_n of {label} (APFL; mean over agents and seeds, [min, max]):", "",
                      "| episode | " + " | ".join(str(e) for e in ab["episode"]) + " |",
                      "| --- |" + " --- |" * len(ab["episode"]),
                      "| alpha | " + " | ".join(f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi
                                              in zip(ab["mean"], ab["min"], ab["max"], strict=True)) + " |", ""]
    return "\n".join(lines) + "\n"


def write_report(report: dict[str, Any], results: list[RunResult], out: Path, command: str = "",
                 wall_s: float | None = None) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {"report.json": out / "report.json", "report.md": out / "report.md", "curves.csv": out / "curves.csv"}
    full = {**report, "command": command, "compare_wall_s": wall_s}
    paths["report.json"].write_text(json.dumps(full, indent=1, default=float))
    paths["report.md"].write_text(render_markdown(report, command, wall_s))
    with open(paths["curves.csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "label", "algo", "alpha", "seed", "episode", "mean_return", "avg_rate_bps"])
        for r in results:
            for t, (ret, rate) in enumerate(zip(r.curve, r.avg_rate_bps, strict=True)):
                w.writerow([r.cell.scenario_label, r.cell.label, r.cell.algo, r.cell.alpha, r.cell.seed, t,
                            f"{ret:.6f}", f"{rate:.1f}"])
    return paths


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(report: dict[str, Any], out: Path) -> list[Path]:
    """Fig. 2 (curves, mean and min-max band), Fig. 3 (per-UAV return), Fig. 4 (alpha sweep)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from pfdrl_cli.errors import UsageError

        raise UsageError("figures need matplotlib: pip install 'pfdrl[plot]' (or pass --no-figures)") from None
    paths = []
    for sc_label, s in report["scenarios"].items():
        fig, ax = plt.subplots(figsize=(7, 4))
        for label, st in s["algorithms"].items():
            cb = st["curve_blocks"]
            x = np.arange(len(cb["mean"])) * mt.BLOCK
            ax.plot(x, cb["mean"], label=label)
            ax.fill_between(x, cb["min"], cb["max"], alpha=0.2)
        ax.set_xlabel("training episode")
        ax.set_ylabel("return per UAV (mean of 10 episodes)")
        ax.set_title(f"Fig. 2: {sc_label} ({len(next(iter(s['algorithms'].values()))['seeds'])} seeds, min-max band)")
        ax.legend()
        paths.append(_save(plt, fig, out / f"fig2_curves_{sc_label}.png"))
        if s["pf_label"] and "maddpg" in s["algorithms"]:
            pf, base = s["algorithms"][s["pf_label"]], s["algorithms"]["maddpg"]
            key = "per_uav_local_return" if pf["per_uav_local_return"] and base["per_uav_local_return"] \
                else "per_uav_return"
            n = len(pf[key])
            fig, ax = plt.subplots(figsize=(6, 4))
            xs = np.arange(n)
            for off, st, name in ((-0.2, base, "maddpg"), (0.2, pf, s["pf_label"])):
                per_seed = np.array(st[key + "_per_seed"])
                err = np.abs(np.percentile(per_seed, [2.5, 97.5], axis=0) - per_seed.mean(0))
                ax.bar(xs + off, st[key], 0.4, yerr=err, capsize=3, label=name)
            ax.set_xticks(xs, [f"UAV {i}" for i in range(n)])
            ax.set_ylabel(("local" if key == "per_uav_local_return" else "team") + " return per episode (last 10%)")
            ax.set_title(f"Fig. 3: per-UAV {'local' if key == 'per_uav_local_return' else 'team'} return, {sc_label}")
            ax.legend()
            paths.append(_save(plt, fig, out / f"fig3_per_uav_{sc_label}.png"))
        sweep = {fr["label"]: float(a) for a, fr in sorted(s["alpha_sweep"].items(), key=lambda kv: float(kv[0]))}
        if sweep and "maddpg" in s["algorithms"]:
            fig, ax = plt.subplots(figsize=(7, 4))
            for lb in ["maddpg", *sweep]:
                st = s["algorithms"][lb]
                cb = st["curve_blocks"]
                name = lb if lb == "maddpg" else f"L:G {round(10 * sweep[lb])}:{10 - round(10 * sweep[lb])}"
                ax.plot(np.arange(len(cb["mean"])) * mt.BLOCK, cb["mean"], label=name)
            ax.set_xlabel("training episode")
            ax.set_ylabel("return per UAV (mean of 10 episodes)")
            ax.set_title(f"Fig. 4: mixing weight alpha, {sc_label}")
            ax.legend()
            paths.append(_save(plt, fig, out / f"fig4_alpha_{sc_label}.png"))
    return paths
