"""One HTML page for a run or a comparison of runs (``aptrl report RUN [RUN ...] --html``).

The page holds the figures, a table of key numbers per run (final and best test return,
time to a target return, and for fin-ray runs total thrust and efficiency against the
baseline's best sinusoids), the seed groups with their time to target, each run's config
with the fields in which the compared runs differ, and the command that made each run.

It is self-contained: inline style, no script, nothing fetched from the network. Figures
and files are linked by paths relative to the page, so the page reads offline and from a
copied folder (a single run's page lives in the run folder; a comparison page links the
other runs' folders beside it); ``embed=True`` puts the figures into the page itself as
data URIs, for a page that travels alone.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import shlex
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.groups import (
    SEED_FIELDS,
    Group,
    curve,
    default_targets,
    differing_fields,
    flatten,
    group_runs,
    groups_figure,
    return_family,
    target_table,
    time_to_target,
)
from aptrl.analysis.runs import Run, load_run

#: the figures of a run folder in the order the page shows them (others follow by name)
FIGURE_ORDER = ("learning_curve", "compare", "groups", "rewards", "control", "trajectories", "ks_spacetime",
                "telemetry")


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        return f"{value:,.0f}" if abs(value) >= 1e4 else f"{value:.{digits}g}"
    if isinstance(value, (int, np.integer)):
        return f"{int(value):,}"
    return str(value)


def _last_ok(run: Run) -> int | None:
    """Row of the last evaluation whose test episodes did not fail."""
    ev = run.evals
    if "interactions" not in ev or not len(ev["interactions"]):
        return None
    order = np.argsort(ev["interactions"], kind="stable")
    ok = [k for k in order if not (ev.get("test_failed") is not None and ev["test_failed"][k] > 0)]
    return int(ok[-1]) if ok else None


def key_numbers(run: Run, target: float, baseline: Any = None) -> dict[str, Any]:
    """The run's row of the key-number table. ``baseline``: a read baseline
    (:func:`aptrl.analysis.finray.read_baseline`) or ``None``."""
    from aptrl.analysis.finray import is_finray

    ev = run.evals
    row: dict[str, Any] = {"run": run.path.name, "label": run.label, "algo": run.config.get("algo", "?"),
                           "seed": run.config.get("seed", "?"), "state": run.status.get("state", "?"),
                           "interactions": run.status.get("interactions"), "wall_time": run.status.get("wall_time"),
                           "evaluations": len(ev.get("interactions", ()))}
    last = _last_ok(run)
    if last is not None:
        x, y = curve(run)
        best = int(np.argmax(y))
        row.update(final_return=float(ev["test_return"][last]), final_at=int(ev["interactions"][last]),
                   best_return=float(y[best]), best_at=int(x[best]))
    row["target"] = target
    row["target_interactions"], row["target_wall_time"] = time_to_target(run, target)
    if is_finray(run) and last is not None:
        ok = ~(np.asarray(ev.get("test_failed", np.zeros(len(ev["interactions"]))), dtype=float) > 0)
        thrust = np.where(ok, ev["test_thrust_sum"], np.nan)
        eta = np.where(ok, ev["test_efficiency_final"], np.nan)
        row.update(thrust_final=float(thrust[last]), thrust_best=float(np.nanmax(thrust)),
                   eta_final=float(eta[last]), eta_best=float(np.nanmax(eta)))
        if baseline is not None:
            if "thrust" in baseline.cases:
                ref = float(baseline.cases["thrust"]["total_thrust"])
                row.update(thrust_ref=ref, thrust_best_vs=row["thrust_best"] / ref - 1.0,
                           thrust_final_vs=row["thrust_final"] / ref - 1.0)
            if "efficiency" in baseline.cases:
                ref = float(baseline.cases["efficiency"]["efficiency"])
                row.update(eta_ref=ref, eta_best_vs=row["eta_best"] / ref - 1.0,
                           eta_final_vs=row["eta_final"] / ref - 1.0)
    return row


def command_of(run: Run, defaults: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> tuple[str, str]:
    """The command that made the run and how it is known: ``recorded`` (the run folder
    stores the command line) or ``reconstructed`` (from ``config.json``: ``aptrl train`` with
    every field that differs from ``defaults(config)``, or with every field when no defaults
    are given; fields the trainer adds, ``env_info``, are left out)."""
    argv = run.meta.get("argv")
    if argv:
        head = ["aptrl"] if Path(str(argv[0])).name in ("aptrl", "__main__.py", "cli.py") else ["python", str(argv[0])]
        return shlex.join(head + [str(a) for a in argv[1:]]), "recorded"
    cfg = dict(run.config)
    env = str(cfg.pop("env", "?"))
    cfg.pop("env_info", None)
    base_tree = defaults(run.config) if defaults is not None else None
    flat = _options(cfg, base_tree)
    base = _options(base_tree, base_tree) if base_tree is not None else {}
    words = ["aptrl", "train", env]
    for key, value in flat.items():
        if value is None or (key in base and base[key] == value):  # None: unset, no option spells it
            continue
        if key in base and isinstance(value, list) and list(base[key] or []) == value:
            continue
        shown = json.dumps(value) if isinstance(value, (dict, list)) else (
            str(value).lower() if isinstance(value, bool) else str(value))
        words += ["--" + key.replace("_", "-"), shown]
    return shlex.join(words), "reconstructed"


def _options(cfg: dict[str, Any], defaults: dict[str, Any] | None, prefix: str = "") -> dict[str, Any]:
    """Config values by command-line option name: nested sections (``eval``, ``agent``)
    become dotted names, while a field whose value is a mapping itself (``env_kwargs``,
    ``reward_constants``: empty mappings by default) stays one option. Without defaults
    every mapping is taken for a section."""
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        sub = None if defaults is None else defaults.get(key)
        section = isinstance(value, dict) and value and (defaults is None or (isinstance(sub, dict) and sub))
        if section:
            out.update(_options(value, sub if isinstance(sub, dict) else None, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _rel(target: Path, page: Path) -> str:
    return Path(os.path.relpath(target.resolve(), page.parent.resolve())).as_posix()


def _figure_key(path: Path) -> tuple[int, str]:
    stem = path.stem
    for k, name in enumerate(FIGURE_ORDER):
        if stem == name:
            return k, stem
    return len(FIGURE_ORDER), stem


def _img(path: Path, page: Path, embed: bool, alt: str) -> str:
    src = ("data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()) if embed else _rel(path, page)
    return (f'<figure><a href="{html.escape(_rel(path, page))}"><img src="{html.escape(src)}" '
            f'alt="{html.escape(alt)}"></a><figcaption>{html.escape(path.name)}</figcaption></figure>')


_STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1320px;
padding:0 24px 48px;color:#1d2330;line-height:1.45}
h1{font-size:1.6em;margin:24px 0 4px}h2{margin-top:36px;border-bottom:2px solid #d6dbe4;padding-bottom:4px}
h3{margin:24px 0 6px}.sub{color:#5a6272;margin:0 0 12px}
nav{position:sticky;top:0;background:#fff;padding:8px 0;border-bottom:1px solid #e3e6ec;z-index:1}
nav a{margin-right:16px;color:#2457a6;text-decoration:none;font-weight:600}
table{border-collapse:collapse;font-size:13px;margin:8px 0 4px}
th,td{border:1px solid #d6dbe4;padding:4px 8px;text-align:right;vertical-align:top}
th{background:#eef1f6;text-align:center}td.l,th.l{text-align:left}
tr:nth-child(even) td{background:#fafbfc}td.diff{background:#fff4d6 !important;font-weight:600}
.good{color:#17803d}.bad{color:#b42318}
figure{margin:10px 0 18px}figure img{max-width:100%;border:1px solid #e3e6ec}
figcaption{font-size:12px;color:#5a6272}
pre{background:#f5f7fa;border:1px solid #e3e6ec;padding:8px;overflow-x:auto;font-size:12px;white-space:pre-wrap;
word-break:break-all}
details{margin:6px 0}summary{cursor:pointer;color:#2457a6}.note{font-size:13px;color:#5a6272;max-width:1000px}
"""


def _pct(value: Any) -> str:
    if value is None or not isinstance(value, float) or not math.isfinite(value):
        return ""
    cls = "good" if value >= 0 else "bad"
    return f' <span class="{cls}">({value:+.0%})</span>'


def _key_table(rows: list[dict[str, Any]], has_finray: bool, has_baseline: bool) -> str:
    head = ["run", "strategy", "algo", "seed", "state", "interactions", "wall time [s]", "final test return",
            "best test return (at interactions)", "target", "to target: interactions", "to target: wall time [s]"]
    if has_finray:
        head += ["sum C_T last eval", "best sum C_T", "eta last eval", "best eta"]
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for r in rows:
        cells = [f'<td class="l">{html.escape(r["run"])}</td>', f'<td class="l">{html.escape(r["label"])}</td>',
                 f"<td>{html.escape(str(r['algo']))}</td>", f"<td>{html.escape(str(r['seed']))}</td>",
                 f"<td>{html.escape(str(r['state']))}</td>", f"<td>{_fmt(r['interactions'])}</td>",
                 f"<td>{_fmt(r['wall_time'])}</td>", f"<td>{_fmt(r.get('final_return'))}</td>",
                 f"<td>{_fmt(r.get('best_return'))} ({_fmt(r.get('best_at'))})</td>", f"<td>{_fmt(r['target'])}</td>",
                 f"<td>{_fmt(r['target_interactions'])}</td>", f"<td>{_fmt(r['target_wall_time'])}</td>"]
        if has_finray:
            cells += [f"<td>{_fmt(r.get('thrust_final'))}{_pct(r.get('thrust_final_vs'))}</td>",
                      f"<td>{_fmt(r.get('thrust_best'))}{_pct(r.get('thrust_best_vs'))}</td>",
                      f"<td>{_fmt(r.get('eta_final'))}{_pct(r.get('eta_final_vs'))}</td>",
                      f"<td>{_fmt(r.get('eta_best'))}{_pct(r.get('eta_best_vs'))}</td>"]
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _group_table(rows: list[dict[str, Any]], groups: Sequence[Group], page: Path) -> str:
    head = ["group", "runs", "env, reward", "target return", "reached", "interactions to target: mean (min-max)",
            "wall time to target [s]: mean (min-max)"]
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for r, g in zip(rows, groups, strict=True):
        fam = ", ".join(x for x in r["family"] if x)
        members = ", ".join(f"<a href='{html.escape(_rel(run.path / 'config.json', page))}'>"
                            f"{html.escape(run.path.name)}</a>" for run in g.runs)
        out.append(
            f'<tr><td class="l">{html.escape(r["group"])}</td><td class="l">{members}</td>'
            f'<td class="l">{html.escape(fam)}</td>'
            f'<td>{_fmt(r["target"])}</td><td>{r["reached"]} of {r["runs"]}</td>'
            f'<td>{_spread(r, "interactions")}</td><td>{_spread(r, "wall_time")}</td></tr>')
    out.append("</table>")
    return "\n".join(out)


def _spread(row: dict[str, Any], key: str) -> str:
    """``mean (min-max)`` of a target-table entry; a dash where no run reached the target."""
    if not math.isfinite(row[f"{key}_mean"]):
        return "\u2013"
    if row["reached"] == 1:
        return _fmt(row[f"{key}_mean"])
    return f"{_fmt(row[f'{key}_mean'])} ({_fmt(row[f'{key}_min'])}-{_fmt(row[f'{key}_max'])})"


def _missing_figures(run: Run) -> list[str]:
    """What a run folder lacks for the figures it could have (said on the page, not skipped silently)."""
    from aptrl.analysis.finray import episode_files, is_finray
    from aptrl.analysis.ks import is_ks

    if episode_files(run):
        return []
    if is_ks(run):
        return ["no stored test episodes (episodes/eval_*.npz): no KS space-time figure"]
    if is_finray(run):
        return ["no stored test episodes (episodes/eval_*.npz): no control or trajectory figures"]
    return []


def _config_table(runs: Sequence[Run], fields: list[str]) -> str:
    if not fields:
        return "<p>The runs' configs are identical.</p>" if len(runs) > 1 else ""
    flat = [flatten(r.config) for r in runs]
    out = ['<table><tr><th class="l">field</th>' + "".join(f"<th>{html.escape(r.path.name)}</th>" for r in runs)
           + "</tr>"]
    for k in fields:
        values = [json.dumps(f.get(k), default=str) if k in f else "(absent)" for f in flat]
        cls = ' class="l diff"' if k.split(".")[0] not in SEED_FIELDS else ' class="l"'
        out.append(f'<tr><td class="l">{html.escape(k)}</td>'
                   + "".join(f"<td{cls}>{html.escape(v)}</td>" for v in values) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def html_report(
    paths: Sequence[str | Path],
    out: Path | None = None,
    baseline: str | Path | None = None,
    group_by: Sequence[str] | None = None,
    target: float | None = None,
    defaults: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    embed: bool = False,
    title: str = "",
) -> Path:
    """Draw every figure (:func:`aptrl.analysis.figures.report`, and the seed groups' figure
    with several runs) and write the page to ``out`` (default: ``report.html`` in the first
    run's folder). Returns the page's path."""
    from aptrl.analysis.figures import report
    from aptrl.analysis.finray import read_baseline

    runs = [load_run(p) for p in paths]
    page = Path(out) if out is not None else runs[0].path / "report.html"
    page.parent.mkdir(parents=True, exist_ok=True)
    report(paths, baseline=baseline)  # per-run figures and, with several runs, figures/compare.png
    groups: list[Group] = group_runs(runs, group_by)
    compare_dir = runs[0].path / "figures"
    group_fig = None
    if len(runs) > 1:
        group_fig = groups_figure(groups, compare_dir / "groups.png")
    best = read_baseline(baseline) if baseline is not None else None
    targets = default_targets(runs)
    rows = [key_numbers(r, target if target is not None else targets.get(return_family(r), math.nan), best)
            for r in runs]
    group_rows = target_table(groups, target)
    fields = differing_fields(runs)
    has_finray = any("thrust_final" in r for r in rows)

    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
             f"<title>{html.escape(title or 'aptrl report: ' + ', '.join(r.path.name for r in runs))}</title>"
             f"<style>{_STYLE}</style></head><body>",
             f"<h1>{html.escape(title or 'aptrl report')}</h1>",
             f"<p class='sub'>{len(runs)} run(s): {html.escape(', '.join(r.path.name for r in runs))}. "
             f"Made {time.strftime('%Y-%m-%d %H:%M %Z')} from the run folders alone.</p>",
             "<nav><a href='#numbers'>Key numbers</a><a href='#groups'>Seed groups</a><a href='#figures'>Figures</a>"
             "<a href='#configs'>Configs</a><a href='#commands'>Commands</a></nav>",
             "<h2 id='numbers'>Key numbers</h2>", _key_table(rows, has_finray, best is not None)]
    notes = ["<b>final</b>: the last evaluation whose test episodes did not diverge; <b>best</b>: the highest "
             "mean test return over those evaluations (diverged ones count nowhere: their return is that of a "
             "cut-short episode); \u2013: every evaluation diverged.",
             "<b>target</b>: " + (f"{target:g}, given" if target is not None else
                                  "per env and reward, the highest test return that every compared run reaches "
                                  "(the smallest of their best returns)")
             + "; <b>to target</b>: the interactions and wall time of the first evaluation at or above it."]
    if has_finray:
        if best is not None:
            ref_t = best.cases.get("thrust", {}).get("total_thrust", math.nan)
            ref_e = best.cases.get("efficiency", {}).get("efficiency", math.nan)
            notes.append(f"<b>sum C_T</b>, <b>eta</b>: total thrust and efficiency of the test episode; in brackets "
                         f"against the baseline's best sinusoids (<a href='{html.escape(_rel(best.path, page))}'>"
                         f"{html.escape(best.path.name)}</a>): highest total thrust {_fmt(float(ref_t))}, highest "
                         f"efficiency {_fmt(float(ref_e))}.")
        else:
            notes.append("<b>sum C_T</b>, <b>eta</b>: total thrust and efficiency of the test episode (no baseline "
                         "given: <code>--baseline DIR</code> compares them with the best sinusoids).")
    parts.append("<p class='note'>" + "<br>".join(notes) + "</p>")

    parts.append("<h2 id='groups'>Seed groups</h2>")
    by = (f"the fields {', '.join(group_by)}" if group_by else
          "equal configs but for " + ", ".join(SEED_FIELDS))
    parts.append(f"<p class='note'>Runs are grouped by {html.escape(by)}. Mean with a 95 % percentile-bootstrap "
                 "interval over the group's runs (resampled with replacement), over the span all of them cover; "
                 "with few seeds the interval is rough.</p>")
    parts.append(_group_table(group_rows, groups, page))

    parts.append("<h2 id='figures'>Figures</h2>")
    if group_fig is not None:
        parts.append("<h3>Comparison</h3>")
        for f in (compare_dir / "compare.png", group_fig):
            if f.exists():
                parts.append(_img(f, page, embed, f"comparison: {f.stem}"))
    for run in runs:
        figs = sorted((p for p in (run.path / "figures").glob("*.png") if p.stem not in ("compare", "groups")),
                      key=_figure_key)
        parts.append(f"<h3>{html.escape(run.path.name)} ({html.escape(run.label)})</h3>")
        if not figs:
            parts.append("<p>No figures.</p>")
        parts.extend(f"<p class='note'>{html.escape(m)}</p>" for m in _missing_figures(run))
        parts.extend(_img(f, page, embed, f"{run.path.name}: {f.stem}") for f in figs)

    parts.append("<h2 id='configs'>Configs</h2>")
    if len(runs) > 1:
        parts.append("<p class='note'>The fields in which the compared runs differ (highlighted: fields that "
                     "change the method; the others only the seed or the output folder).</p>")
        parts.append(_config_table(runs, fields))
    for run in runs:
        files = [n for n in ("config.json", "eval.csv", "metrics.csv", "status.json", "events.log")
                 if (run.path / n).exists()]
        links = " · ".join(f"<a href='{html.escape(_rel(run.path / n, page))}'>{n}</a>" for n in files)
        parts.append(f"<h3>{html.escape(run.path.name)}</h3><p class='note'>{links}; made by commit "
                     f"<code>{html.escape(str(run.meta.get('git_commit', '?')))}</code> on "
                     f"{html.escape(str(run.meta.get('host', '?')))}, {html.escape(str(run.meta.get('created', '?')))}"
                     "</p>")
        parts.append("<details><summary>full config</summary><pre>"
                     + html.escape(json.dumps(run.config, indent=1)) + "</pre></details>")

    parts.append("<h2 id='commands'>Commands</h2>")
    parts.append("<p class='note'><b>recorded</b>: the command line stored in the run's config.json; "
                 "<b>reconstructed</b>: <code>aptrl train</code> with the config fields that differ from today's "
                 "defaults (runs made before the command was recorded).</p>")
    for run in runs:
        cmd, how = command_of(run, defaults)
        parts.append(f"<h3>{html.escape(run.path.name)} ({how})</h3><pre>{html.escape(cmd)}</pre>")
    parts.append("</body></html>")
    page.write_text("\n".join(parts), encoding="utf-8")
    return page
