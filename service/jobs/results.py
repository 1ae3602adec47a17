"""Results: runs (params + metrics) and the ablation table (group by params, aggregate a metric over seeds)."""

from __future__ import annotations

import csv
import io
import json
import math
import re
import threading
from collections import OrderedDict, defaultdict
from dataclasses import dataclass
from typing import Any, Literal

from sqlalchemy import and_, func, null, or_, select
from sqlalchemy.orm import Session, aliased

from scots_core.fingerprint import differing_fields
from service.db import repo
from service.db.models import Artifact, Job, JobStatus, Metric, MetricSummary, Param, SweepMember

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


def _sweep_scope(conditions: list[Condition]) -> tuple[list[Condition], list[Any]]:
    """`sweep=ID` terms become a job-id restriction: the sweep's members (the jobs it ran and the ones it
    reused) and their children (a pipeline member's train and evaluate jobs), so a resubmitted sweep's table
    holds its reused cells too. The other terms stay param filters."""
    rest, scopes = [], []
    for c in conditions:
        if c.key == "sweep" and c.op == "=":
            members = select(SweepMember.job_id).where(SweepMember.sweep_id == str(c.value))
            scopes.append(or_(Job.id.in_(members), Job.parent_id.in_(members)))
        else:
            rest.append(c)
    return rest, scopes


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
    conditions, scopes = _sweep_scope(conditions)
    base = select(Job.id, Job.kind, Job.status, Job.created_at).where(Job.status == JobStatus.SUCCEEDED, *scopes)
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


def _aggregate(groups: dict[tuple, list[tuple[float, Any]]], group_by: list[str], metric: str) -> list[dict]:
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


def _run_values(metric: str, how: Reduce) -> Any:
    """(job_id, value): the value that represents each run, one `metric_summaries` row per run. `last` is the
    value at the highest step (the first written of equal steps), `best` the largest, `mean` the mean."""
    value = {
        "last": MetricSummary.last_value,
        "best": MetricSummary.best,
        "mean": MetricSummary.total / MetricSummary.count,
    }[how]
    return select(MetricSummary.job_id, value.label("value")).where(MetricSummary.key == metric)


def _equal_texts(value: Any) -> list[str]:
    """The stored JSON texts of every param value Python finds equal to `value` (1 == 1.0 == True)."""
    texts = {json.dumps(value, sort_keys=True)}
    if isinstance(value, bool | int | float) and math.isfinite(value):
        texts.add(json.dumps(float(value)))
        if float(value).is_integer():
            texts.add(json.dumps(int(value)))
            if value in (0, 1):
                texts.add(json.dumps(bool(value)))
    return sorted(texts)


FINGERPRINT = "eval.fingerprint"  # the param holding an evaluation's protocol fingerprint hash
FINGERPRINT_FIELDS = "eval.fingerprint_fields"  # and its fields (`scots_core.fingerprint`)
FINGERPRINT_KINDS = {"evaluate"}  # the job kinds whose runs carry one (plans/evaluate.py writes it)


def table_rows(
    session: Session,
    kind: str | None,
    conditions: list[Condition],
    metric: str,
    group_by: list[str],
    how: Reduce = "last",
) -> list[dict[str, Any]]:
    """The ablation table (`_grouped_rows`), where runs of different protocol fingerprints never share a row:
    the fingerprint is a group key of its own. Each row of evaluation runs carries its `eval.fingerprint`;
    where a group's runs were measured under several, each of its rows also names the fields that differ
    (`fingerprint_differs`) and its values of them (`fingerprint_values`). Tables of runs without a
    fingerprint (data metrics, evaluations recorded before fingerprints) are unchanged."""
    if FINGERPRINT in group_by or (kind is not None and kind not in FINGERPRINT_KINDS):
        return _grouped_rows(session, kind, conditions, metric, group_by, how)
    rows = _grouped_rows(session, kind, conditions, metric, [*group_by, FINGERPRINT], how)
    if all(r[FINGERPRINT] is None for r in rows):
        for r in rows:
            del r[FINGERPRINT]
        return rows
    fields = _fingerprint_fields(session, sorted({r[FINGERPRINT] for r in rows if r[FINGERPRINT] is not None}))
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[json.dumps([r[g] for g in group_by])].append(r)
    for members in groups.values():
        if len(members) < 2:
            continue
        differs = differing_fields([fields.get(r[FINGERPRINT]) or {} for r in members])
        for r in members:
            own = fields.get(r[FINGERPRINT]) or {}
            r["fingerprint_differs"] = differs
            r["fingerprint_values"] = {k: own.get(k) for k in differs}
    return rows


class TableCache:
    """Results tables kept per query while the database's results generation (`repo.results_generation`,
    bumped in the transaction of every write that can change a table) is unchanged: a repeated table costs one
    counter read, and any new metric, param, succeeded job or sweep member recomputes it. Rows are shared
    between callers: treat them as read-only."""

    def __init__(self, size: int = 64) -> None:
        self.size = size
        self.entries: OrderedDict[tuple[Any, ...], tuple[int, list[dict[str, Any]]]] = OrderedDict()
        self.lock = threading.Lock()
        self.hits = self.misses = 0

    def rows(
        self,
        session: Session,
        kind: str | None,
        conditions: list[Condition],
        metric: str,
        group_by: list[str],
        how: Reduce = "last",
    ) -> list[dict[str, Any]]:
        generation = repo.results_generation(session)
        conds = json.dumps([[c.key, c.op, c.value] for c in conditions], sort_keys=True, default=str)
        key = (kind, conds, metric, tuple(group_by), how)
        with self.lock:
            hit = self.entries.get(key)
            if hit is not None and generation is not None and hit[0] == generation:
                self.entries.move_to_end(key)
                self.hits += 1
                return hit[1]
            self.misses += 1
        rows = table_rows(session, kind, conditions, metric, group_by, how)
        if generation is not None:  # the generation read before the table: a write between them recomputes
            with self.lock:
                self.entries[key] = (generation, rows)
                self.entries.move_to_end(key)
                while len(self.entries) > self.size:
                    self.entries.popitem(last=False)
        return rows


def _fingerprint_fields(session: Session, hashes: list[str]) -> dict[str, dict[str, Any]]:
    """fingerprint hash -> its fields, one indexed lookup per hash."""
    out: dict[str, dict[str, Any]] = {}
    fp, ff = aliased(Param, name="fp"), aliased(Param, name="ff")
    for h in hashes:
        q = (
            select(ff.value)
            .select_from(fp)
            .join(ff, and_(ff.job_id == fp.job_id, ff.key == FINGERPRINT_FIELDS))
            .where(fp.key == FINGERPRINT, fp.value == json.dumps(h))
            .limit(1)
        )
        value = session.scalar(q)
        if value is not None:
            out[h] = json.loads(value)
    return out


def _grouped_rows(
    session: Session,
    kind: str | None,
    conditions: list[Condition],
    metric: str,
    group_by: list[str],
    how: Reduce = "last",
) -> list[dict[str, Any]]:
    """The ablation table: one row per group of `group_by` param values with the mean, std (sample, ddof 1; 0
    for one run), n and seeds (the `seed` param, else the first `<stage>.seed` by key) of the succeeded runs'
    `metric`, each run reduced by `how`; runs filtered by `conditions` (a missing param equals null).

    One query, aggregated in SQL: the per-run values are one `metric_summaries` row per run, the group-by,
    filter and seed params come from the index on params(key, job_id); Python receives one row per group."""
    conditions, scopes = _sweep_scope(conditions)
    values = _run_values(metric, how).subquery()
    # a run's seed: `seed`, else its first `<stage>.seed` by key; the few such keys are looked up first, so each
    # is one indexed join and the seed the first of them the run has
    like_seed = select(Param.key).distinct().where(or_(Param.key == "seed", Param.key.like("%.seed")))
    seed_keys = sorted(
        (k for k in session.scalars(like_seed) if k == "seed" or k.endswith(".seed")),  # LIKE ignores case
        key=lambda k: (k != "seed", k),
    )
    q = select(values.c.value.label("v")).select_from(values.join(Job, Job.id == values.c.job_id))
    q = q.where(Job.status == JobStatus.SUCCEEDED, *scopes)
    if kind:
        q = q.where(Job.kind == kind)
    joined: dict[str, Any] = {}
    for i, key in enumerate(dict.fromkeys([*group_by, *(c.key for c in conditions), *seed_keys])):
        p = aliased(Param, name=f"p{i}")
        q = q.outerjoin(p, and_(p.job_id == values.c.job_id, p.key == key))
        joined[key] = p.value
    seeds = [joined[k] for k in seed_keys]
    seed: Any = func.coalesce(*seeds) if len(seeds) > 1 else seeds[0] if seeds else null()
    joined = {k: func.coalesce(v, "null") for k, v in joined.items()}  # a missing param is null
    for c in conditions:
        same = joined[c.key].in_(_equal_texts(c.value))
        q = q.where(same if c.op == "=" else ~same)
    gcols = [joined[g] for g in group_by]
    v = values.c.value
    # one pass: the std comes from the sum of squares (clamped at 0 against rounding)
    sums = (func.avg(v), func.count(), func.sum(v * v), func.aggregate_strings(seed, ","))
    final = q.with_only_columns(*gcols, *sums, maintain_column_froms=True).group_by(*gcols)
    out = []
    for row in session.execute(final):
        *texts, mean_value, n, squares, seed_texts = tuple(row)
        if not n:
            continue  # no group by and no run: the aggregate's one row
        entry: dict[str, Any] = {g: json.loads(t) for g, t in zip(group_by, texts, strict=True)}
        seeds_of = json.loads(f"[{seed_texts}]") if seed_texts else []
        mean_value, n = float(mean_value), int(n)
        var = (float(squares) - n * mean_value * mean_value) / (n - 1) if n > 1 else 0.0
        entry.update(
            {
                "metric": metric,
                "mean": mean_value,
                "std": math.sqrt(max(var, 0.0)),
                "n": n,
                "seeds": sorted(x for x in seeds_of if x is not None),
            }
        )
        out.append((tuple(texts), entry))
    return [entry for _, entry in sorted(out, key=lambda te: te[0])]


def render(rows: list[dict[str, Any]], group_by: list[str], fmt: str, digits: int = 3) -> str:
    """The table as text; when a group's runs were measured under several protocol fingerprints (its rows name
    `fingerprint_differs`), a `fingerprint` column (the hash's first 8 characters) tells them apart."""
    if fmt == "json":
        return json.dumps(rows, indent=2)
    if FINGERPRINT not in group_by and any(r.get("fingerprint_differs") for r in rows):
        rows = [{**r, "fingerprint": str(r.get(FINGERPRINT))[:8]} for r in rows]
        group_by = [*group_by, "fingerprint"]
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


MAX_COMPARE = 50  # runs one comparison takes
_TASK_SUCCESS = re.compile(r"^eval/task(\w+)/success$")


def _flat(prefix: str, node: Any, out: dict[str, Any]) -> dict[str, Any]:
    if isinstance(node, dict) and node:
        for k, v in node.items():
            _flat(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = node
    return out


def _differing(values: list[dict[str, Any]]) -> dict[str, list[Any]]:
    keys = sorted(set().union(*values)) if values else []
    out = {}
    for k in keys:
        column = [v.get(k) for v in values]
        if len({json.dumps(c, sort_keys=True, default=str) for c in column}) > 1:
            out[k] = column
    return out


def compare_runs(session: Session, ids: list[str]) -> dict[str, Any]:
    """Runs side by side: their configs (the fields that differ only), per-task success with each run's value,
    the training curves (an evaluation's come from the train job of its checkpoint) and the evaluation
    fingerprints (the fields that differ). A `KeyError` names an id that is no job."""
    jobs = {j.id: j for j in session.scalars(select(Job).where(Job.id.in_(ids)))}
    missing = [i for i in ids if i not in jobs]
    if missing:
        raise KeyError(missing[0])
    params = _params_of(session, ids)
    # the train job behind each evaluation (its checkpoint's job), whose losses are the run's training curves
    ck_ids = {i: params[i].get("checkpoint_id") for i in ids if jobs[i].kind == "evaluate"}
    q_ck = select(Artifact.id, Artifact.job_id).where(Artifact.id.in_([c for c in ck_ids.values() if c]))
    ck_jobs = {str(a): j for a, j in session.execute(q_ck)}
    curve_job: dict[str, str | None] = {i: ck_jobs.get(ck_ids[i] or "") if i in ck_ids else i for i in ids}
    wanted = set(ids) | {j for j in curve_job.values() if j}
    series: dict[str, dict[str, list[tuple[int, float]]]] = defaultdict(lambda: defaultdict(list))
    q = select(Metric.job_id, Metric.key, Metric.step, Metric.value).where(Metric.job_id.in_(list(wanted)))
    for jid, key, step, value in session.execute(q.order_by(Metric.id)):
        series[jid][key].append((step, value))
    runs: list[dict[str, Any]] = []
    for i in ids:
        job, p = jobs[i], params.get(i, {})
        own = series.get(i, {})
        tasks = {}
        for key, points in own.items():
            m = _TASK_SUCCESS.match(key)
            if m:
                tasks[m.group(1)] = points[-1][1]
        curves_of = series.get(curve_job[i] or "", {})
        curves = {k: v for k, v in curves_of.items() if len(v) > 1}
        runs.append(
            {
                "id": i,
                "kind": job.kind,
                "status": job.status,
                "config_hash": job.config_hash,
                "seed": p.get("seed"),
                "params": p,
                "success": own["eval/success"][-1][1] if "eval/success" in own else None,
                "tasks": tasks,
                "curves_job_id": curve_job[i],
                "curves": {k: [[s, v] for s, v in pts] for k, pts in sorted(curves.items())},
                "fingerprint": p.get(FINGERPRINT_FIELDS),
            }
        )
    fps = [r["fingerprint"] for r in runs if r["fingerprint"] is not None]
    task_keys = sorted({t for r in runs for t in r["tasks"]}, key=lambda t: (len(t), t))
    return {
        "runs": runs,
        "config_diff": _differing([_flat("", jobs[i].spec, {}) for i in ids]),
        "tasks": {t: [r["tasks"].get(t) for r in runs] for t in task_keys},
        "fingerprint_differs": differing_fields(fps) if len(fps) > 1 else [],
    }
