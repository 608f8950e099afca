"""The report's rows as tables: rich (the terminal), markdown, CSV, JSON, and the paper's Table 7 layout.

A row (from `stats.summarize` or `stats.paired`) holds one group and budget; the statistics it
carries (mean, IQM, probability of improvement, paired difference) are found from its fields, and
each gets its own table.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from multipolar_cli.report.runs import (
    DEFAULT_DESIGN,
    DEFAULT_PHYSICS,
    Group,
    env_label,
    env_order,
    group_order,
    label,
)
from multipolar_cli.report.stats import Baseline


@dataclass(frozen=True)
class Stat:
    """One statistic as the tables show it: the row fields that hold it, and how to print it."""

    value: str
    lo: str
    hi: str
    count: str  # the row field counting what it is computed over
    count_name: str  # that count's column header
    title: str  # {c}: the confidence level in %, {b}: the baseline
    digits: int = 1
    signed: bool = False


MEAN = Stat("mean", "lo", "hi", "n_runs", "runs", "mean training return ({c}% bootstrap CI, pivotal)")
IQM = Stat("iqm", "iqm_lo", "iqm_hi", "n_targets", "targets",
           "IQM of the training return ({c}% stratified bootstrap CI over targets, percentile)")
POI = Stat("poi", "poi_lo", "poi_hi", "poi_targets", "targets",
           "probability of improvement over {b}, P(run > {b} run on its target) ({c}% stratified bootstrap CI)",
           digits=2)
PAIRED = Stat("mean_diff", "lo", "hi", "n_pairs", "pairs",
              "difference to {b} on the same target and seed ({c}% bootstrap CI, pivotal; pairs won)", signed=True)


def stats_of(rows: Sequence[dict[str, Any]]) -> list[Stat]:
    return [s for s in (MEAN, IQM, POI, PAIRED) if rows and s.value in rows[0]]


def title(stat: Stat, rows: Sequence[dict[str, Any]], confidence: float = 0.95) -> str:
    baseline = rows[0].get("baseline", rows[0].get("poi_baseline", "")) if rows else ""
    return stat.title.format(c=f"{100 * confidence:g}", b=baseline)


def row_group(row: dict[str, Any]) -> Group:
    return Group(row["env"], row.get("physics", DEFAULT_PHYSICS), row["method"], row["K"], row.get("design", DEFAULT_DESIGN))


def _num(x: float, digits: int, signed: bool = False) -> str:
    text = f"{x:{'+' if signed else ''}.{digits}f}"
    return text.replace("-", "", 1) if float(text) == 0 and text.startswith("-") else text  # no "-0"


def cell(row: dict[str, Any], stat: Stat = MEAN, digits: int | None = None, sep: str = ", ") -> str:
    """`mean (lo, hi)`; `(n=1)` for a mean over one run, `(no CI)` where nothing could be resampled;
    a paired difference adds the pairs it won."""
    d = stat.digits if digits is None else digits
    if stat is POI and Baseline.parse(row["poi_baseline"], "--poi").covers(row_group(row)):
        return "baseline"
    if not row[stat.count] or math.isnan(row[stat.value]):
        return "n/a"
    text = _num(row[stat.value], d, stat.signed)
    if not math.isnan(row[stat.lo]):
        text += f" ({_num(row[stat.lo], d, stat.signed)}{sep}{_num(row[stat.hi], d, stat.signed)})"
    elif stat is MEAN:
        text += f" (n={row[stat.count]})"
    elif stat is not PAIRED:
        text += " (no CI)"
    return text + (f", {row['wins']}/{row['n_pairs']} won" if stat is PAIRED else "")


def _count(stat: Stat, by_at: dict[int, dict[str, Any]]) -> str:
    """The row's count column; "-" for the baseline's own row of a comparison (nothing compared)."""
    if all(cell(r, stat) == "baseline" for r in by_at.values()):
        return "-"
    return str(max(r[stat.count] for r in by_at.values()))


def paired_cell(row: dict[str, Any]) -> str:
    return cell(row, PAIRED)


def pivot(rows: Sequence[dict[str, Any]]) -> tuple[list[int], list[tuple[Group, dict[int, dict]]]]:
    budgets = sorted({r["at"] for r in rows})
    table: dict[Group, dict[int, dict]] = {}
    for r in rows:
        table.setdefault(row_group(r), {})[r["at"]] = r
    return budgets, sorted(table.items(), key=lambda g: group_order(g[0]))


def by_budgets(rows: Sequence[dict[str, Any]]) -> list[list[dict[str, Any]]]:
    """The rows split into one table per set of budgets (envs scored at their own budgets by default)."""
    envs: dict[tuple[str, str], set[int]] = {}
    for r in rows:
        envs.setdefault(row_group(r)[:2], set()).add(r["at"])
    tables: dict[frozenset[int], list[dict[str, Any]]] = {}
    for r in rows:
        tables.setdefault(frozenset(envs[row_group(r)[:2]]), []).append(r)
    return list(tables.values())


def to_markdown(rows: Sequence[dict[str, Any]], confidence: float = 0.95) -> str:
    """One table per statistic and set of budgets; each statistic's title above its tables, unless the
    only one is the mean (the default output)."""
    stats = stats_of(rows)
    titled = stats != [MEAN]
    blocks = []
    for stat in stats:
        for i, part in enumerate(by_budgets(rows)):
            budgets, table = pivot(part)
            lines = [f"{title(stat, rows, confidence)}:", ""] if titled and i == 0 else []
            lines += [f"| env | method | {stat.count_name} | " + " | ".join(f"{b:,}" for b in budgets) + " |",
                      "|---|---|---|" + "---|" * len(budgets)]
            for g, by_at in table:
                n = _count(stat, by_at)
                lines.append(f"| {env_label(g.env, g.physics)} | {label(g.method, g.k, g.design)} | {n} | "
                             + " | ".join(cell(by_at[b], stat) if b in by_at else "" for b in budgets) + " |")
            blocks.append("\n".join(lines) + "\n")
    return "\n".join(blocks)


def to_csv(rows: Sequence[dict[str, Any]]) -> str:
    """One line per row, the row's fields as columns (the same fields as the JSON)."""
    if not rows:
        return ""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def to_json(rows: Sequence[dict[str, Any]]) -> str:
    clean = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in rows]
    return json.dumps(clean, indent=2) + "\n"


def to_rich(rows: Sequence[dict[str, Any]], title_text: str | None = None, confidence: float = 0.95):
    """One rich table per statistic and set of budgets (a Group of them when there are several)."""
    from rich.console import Group as RichGroup
    from rich.table import Table

    tables = []
    for stat in stats_of(rows):
        for part in by_budgets(rows):
            budgets, table = pivot(part)
            t = Table(title=title_text or title(stat, rows, confidence), pad_edge=False)
            for col in ("env", "method", stat.count_name):
                t.add_column(col)
            for b in budgets:
                t.add_column(f"{b:,} steps", justify="right")
            for g, by_at in table:
                n = _count(stat, by_at)
                t.add_row(env_label(g.env, g.physics), label(g.method, g.k, g.design), n,
                          *(cell(by_at[b], stat) if b in by_at else "" for b in budgets))
            tables.append(t)
    return tables[0] if len(tables) == 1 else RichGroup(*tables)


# ----------------------------------------------------------------------------------------------
# the paper's Table 7 layout

PAPER_METHODS = {"mlp": "MLP", "rpl": "RPL", "a2t": "A2T", "a2t-logits": "A2T-logits", "multipolar": "MULTIPOLAR",
                 "multipolar-fixed-agg": "MULTIPOLAR", "multipolar-no-aux-state": "MULTIPOLAR"}
PAPER_VARIANTS = {"multipolar-fixed-agg": "θ_agg fixed to 1", "multipolar-no-aux-state": "F_aux independent of s_t"}


def paper_label(method: str, k: int, design: str = DEFAULT_DESIGN) -> str:
    """The paper's row names: `MLP`, `RPL`, `A2T (K=4)`, `MULTIPOLAR (K=4)`, then any ablation and design."""
    name = PAPER_METHODS.get(method, method) + ("" if method in ("mlp", "rpl") else f" (K={k})")
    extras = [PAPER_VARIANTS[method]] if method in PAPER_VARIANTS else []
    return ", ".join([name, *extras, *([design] if design != DEFAULT_DESIGN else [])])


def steps_label(n: int) -> str:
    """50K, 100K, 1M, 1.5M as the paper heads its columns; other step counts in full."""
    if n >= 1_000_000 and n % 100_000 == 0:
        return f"{n / 1_000_000:g}M"
    if n >= 1_000 and n % 100 == 0:
        return f"{n / 1_000:g}K"
    return f"{n:,}"


def to_paper(rows: Sequence[dict[str, Any]], confidence: float = 0.95) -> str:
    """Markdown in the paper's Table 7 layout: methods as rows (its names and order), one column per env
    and budget, cells `mean (lo,hi)` rounded as it prints them (probabilities to 2 decimals), the best
    of each column in bold. Another physics is another env; one table per statistic."""
    envs = sorted({row_group(r)[:2] for r in rows}, key=lambda e: env_order(*e))
    columns = [(env, physics, at) for env, physics in envs
               for at in sorted({r["at"] for r in rows if row_group(r)[:2] == (env, physics)})]
    methods = sorted({row_group(r)[2:] for r in rows}, key=lambda m: group_order(Group("", "", *m)))
    index = {(row_group(r), r["at"]): r for r in rows}
    blocks = []
    for stat in stats_of(rows):
        digits = 0 if stat.digits == 1 else stat.digits
        grid = [[index.get((Group(env, physics, *m), at)) for env, physics, at in columns] for m in methods]
        text = [[cell(r, stat, digits, sep=",") if r is not None else "–" for r in line] for line in grid]
        for j in range(len(columns)):  # bold: the best shown value of each column (ties too), as the paper
            shown = {i: float(_num(line[j][stat.value], digits)) for i, line in enumerate(grid)
                     if line[j] is not None and line[j][stat.count] and not math.isnan(line[j][stat.value])}
            if len(shown) > 1:
                best = max(shown.values())
                for i, v in shown.items():
                    if v == best:
                        text[i][j] = f"**{text[i][j]}**"
        counts = [r[stat.count] for line in grid for r in line if r is not None and r[stat.count]]
        n = "" if not counts else f"; n = {min(counts)}" + (
            f"-{max(counts)}" if max(counts) > min(counts) else "") + f" {stat.count_name}"
        lines = ["| Methods | " + " | ".join(f"{env_label(env, physics, paper=True)} {steps_label(at)}"
                                               for env, physics, at in columns) + " |",
                 "|---|" + "---|" * len(columns)]
        lines += [f"| {paper_label(*m)} | " + " | ".join(line) + " |" for m, line in zip(methods, text)]
        lines += ["", f"{title(stat, rows, confidence)}{n}; bold: the best of each column."]
        blocks.append("\n".join(lines) + "\n")
    return "\n".join(blocks)

