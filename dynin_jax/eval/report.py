"""Tables of an evaluation: the JSON summary, CSV and Markdown views of it, and the per-task bar plot.

Success of a task = successes / episodes; of a suite = mean over its tasks; macro-average = mean over
suites (the paper's LIBERO average). Robustness = per-family macro-average (LIBERO-Plus) and their mean;
instruction tracks: ID = direct, OOD = mean(commonsense, indirect), gap = ID - OOD (paper §5).
Query statistics are over (task, query) pairs: every policy query a task's lane took part in.
"""

from __future__ import annotations

import csv
import io
import json
import os

import numpy as np

from dynin_jax.eval.config import as_jsonable, short_suite
from dynin_jax.io.files import atomic_write

CSV_FIELDS = ("condition", "suite", "task", "name", "instruction", "successes", "episodes", "success",
              "mean_steps", "evals_per_chunk", "query_ms")
STAT_KEYS = ("query_ms", "evals_per_chunk", "effective_tps", "ms_per_action", "tpf")


def stats(values) -> dict | None:
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return None
    return {"mean": float(v.mean()), "p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)),
            "n": int(v.size)}


def _mean(values):
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def task_row(res: dict) -> dict:
    eps = res["episodes"]
    ok = [e for e in eps if e["success"]]
    q = res.get("queries") or {}
    return {"condition": res["condition"], "suite": res["suite"], "task": int(res["task"]), "name": res["name"],
            "instruction": res["instruction"], "successes": len(ok), "episodes": len(eps),
            "success": len(ok) / len(eps) if eps else 0.0,
            "mean_steps": _mean([e["steps"] for e in ok]),
            "evals_per_chunk": _mean(q.get("evals_per_chunk", [])), "query_ms": _mean(q.get("query_ms", [])),
            "videos": list(res.get("videos", []))}


def _suite_table(rows) -> tuple[dict, float | None]:
    suites: dict[str, list[float]] = {}
    for r in rows:
        suites.setdefault(r["suite"], []).append(r["success"])
    per_suite = {s: float(np.mean(v)) for s, v in suites.items()}
    macro = float(np.mean(list(per_suite.values()))) if per_suite else None
    return per_suite, macro


def summarize(config: dict, conditions, results: dict, wall_s: float, extra: dict | None = None) -> dict:
    """conditions: [Condition]; results: unit key -> unit result, listed in unit order."""
    rows = [task_row(r) for r in results.values()]
    by_cond = {}
    for c in conditions:
        crow = [r for r in rows if r["condition"] == c.name]
        per_suite, macro = _suite_table(crow)
        by_cond[c.name] = {"per_suite": per_suite, "macro_average": macro, "family": c.family, "track": c.track,
                           "perturb": c.perturb}
    first = by_cond[conditions[0].name]
    summary = {"per_task": rows, "per_suite": first["per_suite"], "macro_average": first["macro_average"],
               "conditions": by_cond, "wall_s": float(wall_s), "config": config}
    fams = {n: c["macro_average"] for n, c in by_cond.items() if c["perturb"] and c["track"] is None}
    if fams:
        rob = {"clean": by_cond["clean"]["macro_average"]} if "clean" in by_cond else {}
        rob.update(fams)
        rob["average"] = float(np.mean([v for v in fams.values() if v is not None]))
        summary["robustness"] = rob
    tracks = {c["track"]: c["macro_average"] for c in by_cond.values() if c["track"] and not c["perturb"]}
    if tracks:
        tr = {"tracks": tracks}
        if "direct" in tracks:
            tr["ID"] = tracks["direct"]
        ood = [tracks[t] for t in ("commonsense", "indirect") if t in tracks]
        if ood:
            tr["OOD"] = float(np.mean(ood))
        if "ID" in tr and "OOD" in tr:
            tr["gap"] = tr["ID"] - tr["OOD"]
        summary["instruction_tracks"] = tr
    lat = {}
    for k in STAT_KEYS:
        s = stats([v for r in results.values() for v in (r.get("queries") or {}).get(k, [])])
        if s is not None:
            lat[k] = s
    summary["latency"] = lat
    summary["episodes"] = int(sum(r["episodes"] for r in rows))
    summary["env_steps"] = int(sum(r.get("env_steps", 0) for r in results.values()))
    # env steps of live episodes (= the episodes' step counts) over slot steps (every env of every lane step)
    summary["live_env_steps"] = int(sum(e["steps"] for r in results.values() for e in r["episodes"]))
    summary["env_utilisation"] = summary["live_env_steps"] / summary["env_steps"] if summary["env_steps"] else None
    summary.update(extra or {})
    return as_jsonable(summary)


def _fmt(x, pct=False, nd=1):
    if x is None:
        return "-"
    return f"{100 * x:.{nd}f}" if pct else f"{x:.{nd}f}"


def to_csv(summary: dict) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in summary["per_task"]:
        w.writerow({k: ("" if r[k] is None else r[k]) for k in CSV_FIELDS})
    return buf.getvalue()


def to_markdown(summary: dict) -> str:
    cfg = summary["config"]
    who = cfg.get("checkpoint") or cfg.get("policy")
    util = summary.get("env_utilisation")
    util = "" if util is None else f" (env utilisation {_fmt(util, True)} %)"
    lines = [f"# mjx_libero evaluation: {who}", "",
             f"{summary['episodes']} episodes, {summary['wall_s']:.1f} s wall{util}; policy {cfg.get('policy')}, "
             f"composition {cfg.get('composition') or 'default'}, "
             f"decode {cfg.get('decode') or cfg.get('schedule') or 'default'}"
             f"{'' if cfg.get('block') is None else ', block ' + str(cfg['block'])}"
             f"{'' if cfg.get('tau') is None else ', tau ' + str(cfg['tau'])}, "
             f"execute_steps {summary.get('execute_steps', cfg.get('execute_steps'))}, backend {cfg.get('backend')}.", ""]
    conds = summary["conditions"]
    suites = list(dict.fromkeys(r["suite"] for r in summary["per_task"]))
    lines += ["## Success per suite (%)", "",
              "| condition | " + " | ".join(short_suite(s) for s in suites) + " | macro-average |",
              "|---|" + "---|" * (len(suites) + 1)]
    for name, c in conds.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(c["per_suite"].get(s), True) for s in suites)
                     + f" | {_fmt(c['macro_average'], True)} |")
    if "robustness" in summary:
        rob = summary["robustness"]
        lines += ["", "## Robustness (LIBERO-Plus families, macro-average success %)", "",
                  "| family | success |", "|---|---|"]
        for k, v in rob.items():
            lines.append(f"| {k} | {_fmt(v, True)} |")
    if "instruction_tracks" in summary:
        tr = summary["instruction_tracks"]
        lines += ["", "## Instruction tracks (macro-average success %)", "", "| track | success |", "|---|---|"]
        for k, v in tr["tracks"].items():
            lines.append(f"| {k} | {_fmt(v, True)} |")
        for k in ("ID", "OOD"):
            if k in tr:
                lines.append(f"| **{k}** | {_fmt(tr[k], True)} |")
        if "gap" in tr:
            lines.append(f"| **gap (ID - OOD, pp)** | {_fmt(tr['gap'], True)} |")
    if summary.get("latency"):
        lines += ["", "## Policy queries", "", "| metric | mean | p50 | p90 | n |", "|---|---|---|---|---|"]
        for k, s in summary["latency"].items():
            lines.append(f"| {k} | {s['mean']:.2f} | {s['p50']:.2f} | {s['p90']:.2f} | {s['n']} |")
    lines += ["", "## Success per task", "",
              "| condition | suite | task | instruction | success | % | mean steps (successes) | evals/chunk | query ms |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in summary["per_task"]:
        lines.append(f"| {r['condition']} | {short_suite(r['suite'])} | {r['task']} | {r['instruction']} | "
                     f"{r['successes']}/{r['episodes']} | {_fmt(r['success'], True)} | {_fmt(r['mean_steps'])} | "
                     f"{_fmt(r['evals_per_chunk'], nd=2)} | {_fmt(r['query_ms'])} |")
    return "\n".join(lines) + "\n"


def plot(summary: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = summary["per_task"]
    conds = list(summary["conditions"])
    tasks = list(dict.fromkeys((r["suite"], r["task"]) for r in rows))
    val = {(r["condition"], r["suite"], r["task"]): r["success"] for r in rows}
    width = 0.8 / max(len(conds), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(tasks) * max(1, len(conds)) + 2), 4))
    x = np.arange(len(tasks))
    for i, c in enumerate(conds):
        ax.bar(x + (i - (len(conds) - 1) / 2) * width, [100 * val.get((c, s, t), np.nan) for s, t in tasks],
               width, label=c)
    ax.set_xticks(x)
    ax.set_xticklabels([f"{short_suite(s)}/{t}" for s, t in tasks], rotation=90, fontsize=7)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"success per task (macro-average {_fmt(summary['macro_average'], True)} %)")
    if len(conds) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    atomic_write(path, buf.getvalue())


def write_all(out: str, summary: dict) -> dict:
    paths = {"json": os.path.join(out, "results.json"), "csv": os.path.join(out, "results.csv"),
             "md": os.path.join(out, "results.md"), "png": os.path.join(out, "success_per_task.png")}
    atomic_write(paths["json"], json.dumps(summary, indent=1) + "\n")
    atomic_write(paths["csv"], to_csv(summary))
    atomic_write(paths["md"], to_markdown(summary))
    plot(summary, paths["png"])
    return paths
