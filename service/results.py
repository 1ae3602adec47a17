"""Results: runs (params + metrics) and the ablation table (group by params, aggregate a metric over seeds)."""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Literal

from sqlalchemy import select
from sqlalchemy.orm import Session

from service import repo
from service.models import Job, JobStatus, Metric, Param

Reduce = Literal["last", "best", "mean"]


@dataclass(frozen=True)
class Condition:
    key: str
    op: Literal["=", "!="]
    value: Any


def _parse_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def parse_filter(text: str | None) -> list[Condition]:
    """AND-only grammar: `key=value,key!=value` (also ` and ` between terms); values are JSON or strings."""
    if not text:
        return []
    out = []
    for term in text.replace(" and ", ",").replace(" AND ", ",").split(","):
        term = term.strip()
        if not term:
            continue
        if "!=" in term:
            k, v = term.split("!=", 1)
            out.append(Condition(k.strip(), "!=", _parse_value(v.strip())))
        elif "=" in term:
            k, v = term.split("=", 1)
            out.append(Condition(k.strip(), "=", _parse_value(v.strip())))
        else:
            raise ValueError(f"filter term '{term}' is not key=value or key!=value")
    return out


def _matches(params: dict[str, Any], conditions: list[Condition]) -> bool:
    return all((params.get(c.key) == c.value) if c.op == "=" else (params.get(c.key) != c.value) for c in conditions)


def _params_of(session: Session, job_ids: list[str] | None) -> dict[str, dict[str, Any]]:
    q = select(Param.job_id, Param.key, Param.value)
    if job_ids is not None:
        q = q.where(Param.job_id.in_(job_ids))
    out: dict[str, dict[str, Any]] = defaultdict(dict)
    for jid, key, value in session.execute(q):
        out[jid][key] = json.loads(value)
    return out


def _attach_metrics(session: Session, runs: list[dict], metric: str | None, restrict: bool) -> None:
    by_id = {r["id"]: r for r in runs}
    mq = select(Metric.job_id, Metric.key, Metric.step, Metric.value)
    if restrict:
        mq = mq.where(Metric.job_id.in_(list(by_id)))
    if metric:
        mq = mq.where(Metric.key == metric)
    for jid, mkey, step, mvalue in session.execute(mq.order_by(Metric.id)):
        if jid in by_id:
            by_id[jid]["metrics"].setdefault(mkey, []).append((step, mvalue))


def load_runs(session: Session, kind: str | None, conditions: list[Condition], metric: str | None) -> list[dict]:
    """Every succeeded run that matches: what a table aggregates."""
    q = select(Job.id, Job.kind, Job.status).where(Job.status == JobStatus.SUCCEEDED)
    if kind:
        q = q.where(Job.kind == kind)
    params = _params_of(session, None)
    runs: list[dict[str, Any]] = [
        {"id": jid, "kind": k, "status": st, "params": params.get(jid, {}), "metrics": {}}
        for jid, k, st in session.execute(q)
    ]
    runs = [r for r in runs if _matches(r["params"], conditions)]
    _attach_metrics(session, runs, metric, restrict=False)
    return runs


def page_runs(
    session: Session,
    kind: str | None,
    conditions: list[Condition],
    metric: str | None,
    limit: int = 50,
    page_token: str | None = None,
    batch: int = 500,
) -> tuple[list[dict], str | None]:
    """One page of matching succeeded runs, newest first, and the opaque token of the next page (None: last).

    Jobs are read in keyset order (created_at, id) in batches and filtered on their params, so a page costs
    O(jobs scanned until `limit` matches), not O(all runs); metrics are read for the page's runs only."""
    base = select(Job.id, Job.kind, Job.status, Job.created_at).where(Job.status == JobStatus.SUCCEEDED)
    if kind:
        base = base.where(Job.kind == kind)
    cursor = repo.decode_page_token(page_token) if page_token else None
    page: list[dict] = []
    last: dict[str, Any] = {}
    while len(page) <= limit:
        q = base
        if cursor is not None:
            ts, jid = cursor
            q = q.where((Job.created_at < ts) | ((Job.created_at == ts) & (Job.id < jid)))
        rows = session.execute(q.order_by(Job.created_at.desc(), Job.id.desc()).limit(batch)).all()
        if not rows:
            break
        params = _params_of(session, [r.id for r in rows])
        for r in rows:
            run: dict[str, Any] = {
                "id": r.id,
                "kind": r.kind,
                "status": r.status,
                "params": params.get(r.id, {}),
                "metrics": {},
            }
            if _matches(run["params"], conditions):
                page.append(run)
                last[r.id] = r.created_at
                if len(page) > limit:
                    break
        cursor = (rows[-1].created_at, rows[-1].id)
        if len(rows) < batch:
            break
    token = None
    if len(page) > limit:
        page = page[:limit]
        token = repo.encode_page_token(last[page[-1]["id"]], page[-1]["id"])
    _attach_metrics(session, page, metric, restrict=True)
    return page, token


def reduce_series(series: list[tuple[int, float]], how: Reduce) -> float:
    if how == "last":
        return max(series, key=lambda sv: sv[0])[1]
    if how == "best":
        return max(v for _, v in series)
    return sum(v for _, v in series) / len(series)


def _seed_of(params: dict[str, Any]) -> Any:
    """The run's seed: `seed` itself, else the first `<stage>.seed` (e.g. `augment.seed`)."""
    if "seed" in params:
        return params["seed"]
    for key in sorted(params):
        if key == "seed" or key.endswith(".seed"):
            return params[key]
    return None


def table(runs: list[dict], group_by: list[str], metric: str, how: Reduce) -> list[dict[str, Any]]:
    """One row per group: the group's param values, mean, std (sample, ddof 1; 0 for one run), n, seeds."""
    groups: dict[tuple, list[tuple[float, Any]]] = defaultdict(list)
    for run in runs:
        series = run["metrics"].get(metric)
        if not series:
            continue
        key = tuple(json.dumps(run["params"].get(g), sort_keys=True) for g in group_by)
        groups[key].append((reduce_series(series, how), _seed_of(run["params"])))
    rows = []
    for key in sorted(groups):
        values = [v for v, _ in groups[key]]
        n = len(values)
        mean = sum(values) / n
        std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
        row = {g: json.loads(k) for g, k in zip(group_by, key, strict=True)}
        row.update(
            {
                "metric": metric,
                "mean": mean,
                "std": std,
                "n": n,
                "seeds": sorted(s for _, s in groups[key] if s is not None),
            }
        )
        rows.append(row)
    return rows


def render(rows: list[dict[str, Any]], group_by: list[str], fmt: str, digits: int = 3) -> str:
    if fmt == "json":
        return json.dumps(rows, indent=2)
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow([*group_by, "metric", "mean", "std", "n", "seeds"])
        for r in rows:
            writer.writerow(
                [*(r[g] for g in group_by), r["metric"], r["mean"], r["std"], r["n"], " ".join(map(str, r["seeds"]))]
            )
        return buf.getvalue()
    cells = [
        [str(r[g]) for g in group_by] + [f"{r['mean']:.{digits}g} ± {r['std']:.{digits}g}", str(r["n"])] for r in rows
    ]
    header = [*group_by, rows[0]["metric"] if rows else "metric", "n"]
    if fmt == "markdown":
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
        return "\n".join(lines) + "\n"
    if fmt == "latex":
        esc = [h.replace("_", r"\_") for h in header]
        lines = [r"\begin{tabular}{" + "l" * len(group_by) + "rr}", r"\toprule", " & ".join(esc) + r" \\", r"\midrule"]
        lines += [" & ".join(c).replace("±", r"$\pm$").replace("_", r"\_") + r" \\" for c in cells]
        lines += [r"\bottomrule", r"\end{tabular}"]
        return "\n".join(lines) + "\n"
    raise ValueError(f"format '{fmt}' is not one of json, csv, markdown, latex")
