"""The results page of a recipe workdir: `WORKDIR/docs/results.md` plus its figures (training curves per
objective, success per suite). Every number comes from a file of the workdir (stage markers,
train/metrics.jsonl, evaluate/offline/offline.json, evaluate/rollouts/<setting>/results.json); what is
missing is said on the page.
"""

from __future__ import annotations

import glob
import json
import os

from dynin_jax.recipes.stages import read_json, write_json
from dynin_jax.train.metrics import one_row_per_step

OBJECTIVES = ("po", "wm", "gp", "tu")
SECTIONS = ("## Commands and device time", "## Data", "## Vision tokenizer", "## Training",
            "## Offline metrics (held-out demos)", "## LIBERO success (mjx_libero rollouts)", "## Videos",
            "## Status")


def read_metrics(path: str) -> list[dict]:
    """Rows of a metrics.jsonl (none if it is absent), one per step: rows of steps a resume replayed are
    superseded by the replay's (`train.metrics.one_row_per_step`)."""
    rows = []
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                line = line.strip()
                if line:
                    try:
                        rows.append(json.loads(line))
                    except ValueError:
                        pass  # a line cut by a kill
    return one_row_per_step(rows)


def plot_curves(rows: list[dict], path: str) -> str | None:
    """PNG of the loss per objective (and the mixture loss) over optimizer steps."""
    keys = [k for k in ("loss", *(f"{o}/loss" for o in OBJECTIVES)) if any(k in r for r in rows)]
    if not keys:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for k in keys:
        pts = [(r["step"], r[k]) for r in rows if k in r]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], label=k.replace("/loss", "") if k != "loss" else
                "mixture (eq. stage1_loss)", lw=1.5 if k == "loss" else 1.0)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("masked-diffusion loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_success(table: list[dict], suites: list[str], path: str) -> str | None:
    if not table:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(suites) + 2), 4), dpi=110)
    w = 0.8 / len(table)
    x = np.arange(len(suites) + 1)
    for i, row in enumerate(table):
        vals = [100 * (row["per_suite"].get(s) or 0.0) for s in suites] + [100 * (row["macro"] or 0.0)]
        ax.bar(x + i * w - 0.4 + w / 2, vals, w, label=row["name"])
    ax.set_xticks(x, suites + ["macro"])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _f(x, nd=1, pct=False):
    if x is None:
        return "-"
    return f"{100 * x:.{nd}f}" if pct else f"{x:.{nd}f}"


def _per_suite(res: dict) -> dict:
    """{suite short name: success} from an evaluation summary (per_suite keys may be full or short)."""
    from dynin_jax.recipes.demos import short_name
    return {short_name(k): v for k, v in (res.get("per_suite") or {}).items()}


def _settings_on_disk(recipe) -> list[dict]:
    """The config's rollout settings, then any other finished setting of this workdir (e.g. an earlier
    ablation variant run into the same workdir), read from its recorded inputs."""
    out = list(recipe.cfg["evaluate"]["settings"])
    names = {s["name"] for s in out}
    base = os.path.join(recipe.root, "evaluate", "rollouts")
    for d in sorted(os.listdir(base)) if os.path.isdir(base) else []:
        inputs = read_json(os.path.join(base, d, "_inputs.json"))
        if d not in names and isinstance(inputs, dict) and isinstance(inputs.get("setting"), dict):
            out.append(inputs["setting"])
    return out


def success_table(recipe) -> list[dict]:
    rows = []
    for s in _settings_on_disk(recipe):
        res = read_json(os.path.join(recipe.root, "evaluate", "rollouts", s["name"], "results.json"))
        if not isinstance(res, dict):
            continue
        per_task = res.get("per_task") or []

        def mean(key):
            vals = [t[key] for t in per_task if isinstance(t.get(key), (int, float))]
            return sum(vals) / len(vals) if vals else None
        rows.append({"name": s["name"], "composition": s["composition"], "decode": s["decode"],
                     "extra": {k: v for k, v in s.items() if k not in ("name", "composition", "decode", "episodes")},
                     "per_suite": _per_suite(res), "macro": res.get("macro_average"),
                     "evals_per_chunk": mean("evals_per_chunk"), "query_ms": mean("query_ms"),
                     "episodes": sum(int(t.get("episodes", 0)) for t in per_task), "wall_s": res.get("wall_s"),
                     "dir": os.path.join("evaluate", "rollouts", s["name"])})
    return rows


def write_report(recipe) -> list[str]:
    from dynin_jax.recipes.demos import short_name
    root, cfg = recipe.root, recipe.cfg
    docs = os.path.join(root, "docs")
    os.makedirs(docs, exist_ok=True)
    markers = {s: recipe.unit(s).marker() for s in ("collect", "tokenizer", "train", "evaluate")}
    summ = {k: (m or {}).get("summary", {}) for k, m in markers.items()}
    suites = [short_name(s) for s in recipe.suites()]
    written = []
    L = [f"# {cfg['report']['title']}", "",
         f"Generated by `python -m dynin_jax.recipes.libero` from workdir `{os.path.basename(root)}` "
         f"(config `{cfg.get('config_spec', '')}`). Every number below is read from that workdir's files.", ""]
    table = success_table(recipe)
    head = next((r for r in table if r["composition"] == "goal_guided" and r["decode"] == "bl7" and not r["extra"]),
                None)
    if head is not None:
        L += [f"**Headline:** goal-guided (c) with BL7 decoding reaches {_f(head['macro'], pct=True)}% average "
              f"success over {', '.join(suites)} (issue 11 goal: >= 80%; experts: "
              + ", ".join(f"{short_name(k)} {_f(v, pct=True)}%" for k, v in summ["collect"].get("expert_success", {}).items())
              + ").", ""]

    # ---- commands and device time
    L += [SECTIONS[0], "", "```"]
    inv = []
    p = os.path.join(root, "invocations.jsonl")
    if os.path.exists(p):
        inv = [json.loads(x) for x in open(p) if x.strip()]
    for row in inv:  # one line per invocation (its start row; the end row adds the wall time)
        if not row.get("status", {}).get("started"):
            continue
        end = next((r for r in inv if r.get("time", "") >= row.get("time", "") and r.get("argv") == row.get("argv")
                    and not r.get("status", {}).get("started")), None)
        wall = f"{end['wall_s']:.0f} s" if end else "running"
        L.append("python -m dynin_jax.recipes.libero " + " ".join(row.get("argv", [])[1:])
                 + f"    # {row.get('time', '')}, {wall}, {row.get('device', '')}")
    if not inv:
        L.append(f"python -m dynin_jax.recipes.libero --config {cfg.get('config_spec', '')} --workdir {root}")
    L += ["```", "", "| stage | wall (s) | device |", "|---|---|---|"]
    total = 0.0
    for s in ("collect", "tokenizer", "train", "evaluate"):
        w = summ[s].get("wall_s")
        total += w or 0.0
        L.append(f"| {s} | {_f(w, 0)} | {summ[s].get('device', '')} |")
    L += [f"| **total** | {total:.0f} | |", "",
          "Stage wall times are those of the invocation that finished each stage (a stage resumed after a time "
          "limit counts only its last part; `invocations.jsonl` has every call).", ""]

    # ---- data
    c = summ["collect"]
    L += [SECTIONS[1], ""]
    if c:
        L += [f"Scripted-expert demos, {cfg['collect']['image_size']} px, init states 0..{cfg['collect']['episodes_per_task'] - 1}"
              f" per task ({cfg['collect']['heldout_per_task']} held out), successful episodes only: "
              f"{c.get('train_episodes')} training and {c.get('heldout_episodes')} held-out episodes; one source "
              f"`{cfg['collect']['source']}` with action statistics in `shards/{cfg['collect']['source']}/stats.json`.", "",
              "| suite | attempted | expert success | train | held-out |", "|---|---|---|---|---|"]
        for s, d in c.get("per_suite", {}).items():
            L.append(f"| {short_name(s)} | {d['attempted']} | {_f(d['success'] / max(d['attempted'], 1), pct=True)}% | "
                     f"{d['train']} | {d['heldout']} |")
    else:
        L.append("_collect stage not finished._")
    L.append("")

    # ---- tokenizer
    t = summ["tokenizer"]
    L += [SECTIONS[2], ""]
    if t:
        ev = t.get("eval", {})
        L.append(f"`{t.get('kind')}`, {t.get('tokens_per_image')} tokens per image; held-out renders: PSNR "
                 f"{_f(ev.get('psnr'), 2)} dB, SSIM {_f(ev.get('ssim'), 3)}"
                 + (f", code usage {_f(ev.get('usage'), pct=True)}%, perplexity {_f(ev.get('perplexity'), 0)}"
                    if "usage" in ev else "") + (f" (step {t.get('step')})" if "step" in t else "") + ".")
    else:
        L.append("_tokenizer stage not finished._")
    L.append("")

    # ---- training
    tr = summ["train"]
    L += [SECTIONS[3], ""]
    tc = cfg["train"]
    o = tc["objectives"]
    params = tr.get("params")
    L.append(f"`{tc['model']['preset']}` model ({_f(params / 1e6 if params else None, 1)}M params), B_A = "
             f"{tc['tokens']['num_bins']}, chunk {tc['data']['action_horizon']} x {tc['data']['action_dim']} = "
             f"{tc['layout']['action_len']} tokens, exposure PO:WM:TU:GP = "
             + ":".join(str(o["exposure"].get(k, 0)) for k in ("po", "wm", "tu", "gp")) + ", lambda = ("
             + ", ".join(str(o["lambdas"].get(k, "-")) for k in ("po", "wm", "tu", "gp")) + ")"
             + f", bin-MAE beta {o['bin_mae_beta']}, PO goal dropout {o.get('po_goal_dropout', 0)}; "
             f"{tr.get('step', '-')} updates of {tc['data']['batch_size']} examples x {o['requests_per_step']} "
             f"requests, AdamW peak {tc['optim']['peak_lr']}.")
    if tr.get("stopped_early"):
        L.append(f"Training was {tr['stopped_early']} (`--train-budget-s`), so the learning-rate schedule, "
                 f"set for {tc['optim']['total_steps']} steps, did not finish.")
    rows = read_metrics(os.path.join(root, "train", "metrics.jsonl"))
    png = plot_curves(rows, os.path.join(docs, "training_curves.png"))
    if png:
        written.append(png)
        L += ["", "![training curves](training_curves.png)", ""]
        last = rows[-1]
        L += ["| objective | final loss |", "|---|---|"]
        for k in ("loss", *(f"{x}/loss" for x in OBJECTIVES)):
            if k in last:
                L.append(f"| {k.replace('/loss', '')} | {last[k]:.4f} |")
    else:
        L.append("_no training metrics yet._")
    L.append("")

    # ---- offline
    L += [SECTIONS[4], ""]
    off = read_json(os.path.join(root, "evaluate", "offline", "offline.json"))
    if isinstance(off, dict):
        L += [f"{off.get('num_samples')} held-out samples (demo chunks; normalized action space).", "",
              "| composition | decode | cache | Acc@0.1 | MAE | token acc | evals/chunk | query ms |",
              "|---|---|---|---|---|---|---|---|"]
        for name, m in off.get("action", {}).items():
            L.append(f"| {m['composition']} | {m['decode']} | {m['cache']} | {_f(m['acc_at_0.1'], 3)} | "
                     f"{_f(m['mae'], 4)} | {_f(m['token_acc'], 3)} | {_f(m['evals_per_chunk'], 2)} | "
                     f"{_f(m['query_ms'], 1)} |")
        if "wm" in off:
            L += ["", "| prediction | PSNR (dB) | SSIM | reference: copy | reference: tokenizer recon |",
                  "|---|---|---|---|---|"]
            for key, ref in (("wm", "copy_current"), ("goal", "copy_initial")):
                m = off[key]
                L.append(f"| {'world model x_(t+H)' if key == 'wm' else 'goal state x_T'} | {_f(m['psnr'], 2)} | "
                         f"{_f(m['ssim'], 3)} | {_f(m[ref]['psnr'], 2)} / {_f(m[ref]['ssim'], 3)} | "
                         f"{_f(m['tokenizer_recon']['psnr'], 2)} / {_f(m['tokenizer_recon']['ssim'], 3)} |")
    else:
        L.append("_offline metrics not computed yet._")
    L.append("")

    # ---- success
    L += [SECTIONS[5], ""]
    if table:
        L += ["| composition | decode | extra | " + " | ".join(suites) + " | macro | evals/chunk | query ms | episodes |",
              "|---|---|---|" + "---|" * len(suites) + "---|---|---|---|"]
        for r in table:
            extra = ", ".join(f"{k}={v}" for k, v in r["extra"].items()) or ""
            L.append(f"| {r['composition']} | {r['decode']} | {extra} | "
                     + " | ".join(_f(r["per_suite"].get(s), pct=True) for s in suites)
                     + f" | {_f(r['macro'], pct=True)} | {_f(r['evals_per_chunk'], 2)} | {_f(r['query_ms'], 1)} | "
                       f"{r['episodes']} |")
        png = plot_success(table, suites, os.path.join(docs, "success_per_suite.png"))
        if png:
            written.append(png)
            L += ["", "![success per suite](success_per_suite.png)"]
        if cfg.get("ablation"):
            L += ["", f"Ablation of this workdir: `{cfg['ablation']}`."]
    else:
        L.append("_no rollout results yet (evaluate stage: dynin_jax.eval.run_evaluation)._")
    L.append("")

    # ---- videos
    L += [SECTIONS[6], ""]
    vids = sorted(glob.glob(os.path.join(root, "evaluate", "rollouts", "*", "videos", "**", "*.*"), recursive=True))
    vids = [v for v in vids if v.rsplit(".", 1)[-1].lower() in ("mp4", "gif", "webm")]
    L += [f"- [{os.path.relpath(v, os.path.join(root, 'evaluate', 'rollouts'))}]({os.path.relpath(v, docs)})"
          for v in vids[:40]] or ["_no videos yet._"]
    L.append("")

    # ---- status
    status = read_json(os.path.join(root, "status.json")) or {}
    L += [SECTIONS[7], "", "| stage | finished |", "|---|---|"]
    for s in ("collect", "tokenizer", "train", "evaluate"):
        L.append(f"| {s} | {(markers[s] or {}).get('finished_at', 'no')} |")
    for k, v in (status.get("notes") or {}).items():
        L.append(f"\n- {k}: {v}")
    L.append("")

    path = os.path.join(docs, "results.md")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write("\n".join(L))
    os.replace(tmp, path)
    written.append(path)
    written.append(write_json(os.path.join(docs, "results_summary.json"),
                              {"success": table, "offline": off if isinstance(off, dict) else None,
                               "stages": summ}))
    return written
