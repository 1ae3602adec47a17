"""Results: runs (params + metrics) and the ablation table (group by params, aggregate a metric over seeds)."""

from __future__ import annotations

import csv
import gc
import hashlib
import io
import json
import logging
import math
import re
import threading
import time
from collections import OrderedDict, defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from sqlalchemy import and_, delete, func, null, or_, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.orm import Session, aliased, sessionmaker
from sqlalchemy.sql.selectable import Join

from scots_core.fingerprint import differing_fields
from service.db import repo
from service.db.models import (
    Artifact,
    Job,
    JobStatus,
    Metric,
    MetricSummary,
    Param,
    SweepMember,
    TableQuery,
    utcnow,
)
from service.jobs.columns import (
    RunColumns,
    aggregate,
    distinct_param_keys,
    plain_rows,
    seed_order,
    sorted_seeds,
    summary_value,
)

Reduce = Literal["last", "best", "mean"]
log = logging.getLogger(__name__)
RECORD_EVERY_S = 3600.0  # a table served from the cache is recorded as asked at most this often
KEEP_QUERIES = 256  # asked tables remembered (the most recent)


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


def _run_values(metric: str, how: Reduce) -> Any:
    """(job_id, value): the value that represents each run, one `metric_summaries` row per run
    (`columns.summary_value`)."""
    return select(MetricSummary.job_id, summary_value(how).label("value")).where(MetricSummary.key == metric)


class _DrivingJoin(Join):
    """An inner join whose left side drives the loop: SQLite (nested loops only) must scan the metric's rows,
    which its covering index on metric_summaries(key, job_id, ...) yields in job id order, and look each job's
    params and status up from there; ids in order keep those lookups on the pages the previous one read.
    Left to itself SQLite drives from jobs(kind, status) in creation order, a random walk through every other
    index, 2-2.5x slower at 100,000 runs. Rendered as SQLite's CROSS JOIN, its documented way of fixing the
    order of a join; a plain JOIN elsewhere (PostgreSQL chooses its own join)."""

    inherit_cache = True


@compiles(_DrivingJoin, "sqlite")
def _driving_join_sqlite(join: _DrivingJoin, compiler: Any, **kw: Any) -> str:
    kw["asfrom"] = True
    left = compiler.process(join.left, **kw)
    right = compiler.process(join.right, **kw)
    return f"{left} CROSS JOIN {right} ON {compiler.process(join.onclause, **kw)}"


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


def _table_keys(kind: str | None, group_by: list[str]) -> list[str]:
    """The keys a table groups its runs by: `group_by`, and the fingerprint where the runs carry one."""
    if FINGERPRINT in group_by or (kind is not None and kind not in FINGERPRINT_KINDS):
        return list(group_by)
    return [*group_by, FINGERPRINT]


def table_rows(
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

    Runs of different protocol fingerprints never share a row: the fingerprint is a group key of its own. Each
    row of evaluation runs carries its `eval.fingerprint`; where a group's runs were measured under several,
    each of its rows also names the fields that differ (`fingerprint_differs`) and its values of them
    (`fingerprint_values`). Tables of runs without a fingerprint (data metrics, evaluations recorded before
    fingerprints) have no fingerprint column."""
    keys = _table_keys(kind, group_by)
    table = RunTable.build(session, kind, conditions, metric, keys, how)
    return _with_fingerprints(session, table.rows(), group_by, keys)


def _with_fingerprints(
    session: Session, rows: list[dict[str, Any]], group_by: list[str], keys: list[str]
) -> list[dict[str, Any]]:
    """`rows` grouped by `keys` as `table_rows` returns them: without a fingerprint column where no run has
    one, else with the differing fields named in groups of several fingerprints. New dicts: `rows` is kept."""
    rows = [dict(r) for r in rows]
    if keys == group_by:
        return rows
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


class RunTable:
    """A table's runs read by the SQL query (`_run_query`), each with its group key (the keys' param values as
    stored JSON texts), value and seed, and the table's rows aggregated from them: the reference the column
    store (`columns.RunColumns`, what `TableCache` serves) is held to, and the table where nothing is cached."""

    def __init__(self, metric: str, keys: list[str], seed_keys: list[str] | None = None) -> None:
        self.metric, self.keys = metric, keys
        self.seed_keys = seed_keys or []  # the param keys its runs' seeds were read from (`find_seed_keys`)
        # group key -> job id -> (value, the seed's JSON text)
        self.groups: dict[tuple[str, ...], dict[str, tuple[float, str | None]]] = {}

    def __len__(self) -> int:
        return sum(len(m) for m in self.groups.values())

    def load(self, session: Session, query: Any) -> None:
        """Put every run the per-run query (`_run_query`) returns; a null (or NaN) value is no value."""
        end = len(self.keys) + 1
        groups = self.groups
        shared: dict[tuple[str, ...], dict[str, tuple[float, str | None]]] = {}
        for row in plain_rows(session, query):
            value = row[end]
            if value is None or value != value:
                continue
            key = row[1:end]
            members = shared.get(key)
            if members is None:
                members = shared[key] = groups.setdefault(key, {})
            members[row[0]] = (float(value), row[end + 1])

    @classmethod
    def build(
        cls, session: Session, kind: str | None, conditions: list[Condition], metric: str, keys: list[str], how: Reduce
    ) -> RunTable:
        """The table of every run `_run_query` admits."""
        table = cls(metric, keys, find_seed_keys(session))
        table.load(session, _run_query(session, kind, conditions, metric, keys, how, seed_keys=table.seed_keys))
        return table

    def rows(self) -> list[dict[str, Any]]:
        """One row per group, in the order of the groups' stored texts."""
        return [self._aggregate(key, list(self.groups[key].values())) for key in sorted(self.groups)]

    def _aggregate(self, key: tuple[str, ...], members: list[tuple[float, str | None]]) -> dict[str, Any]:
        mean, std = aggregate(np.array([v for v, _ in members], dtype=np.float64))
        entry: dict[str, Any] = {g: json.loads(t) for g, t in zip(self.keys, key, strict=True)}
        texts = [t for _, t in members if t is not None]  # the seeds' JSON texts, parsed in one call
        parsed = json.loads(f"[{','.join(texts)}]") if texts else []
        seeds = sorted_seeds([x for x in parsed if x is not None])
        entry.update({"metric": self.metric, "mean": mean, "std": std, "n": len(members), "seeds": seeds})
        return entry


class _Cached:
    def __init__(self, generation: int, rows: list[dict[str, Any]]) -> None:
        self.generation, self.rows = generation, rows
        self.runs = sum(r["n"] for r in rows)


class TableCache:
    """Results tables, aggregated from a column store of every succeeded run (`columns.RunColumns`) and kept
    per query with the database's results generation (`repo.results_generation`, bumped in the transaction
    of every write that can change a table, which also stamps the written job with it). A repeated table costs
    one counter read; after writes, the store reads the jobs stamped above its generation again (one indexed
    query for them alone) and the table is aggregated anew from the columns, a few vectorised passes (tens of
    milliseconds at 100,000 runs). Tables are dropped oldest first beyond `size` or `max_runs` runs in all.
    Rows are shared between callers: treat them as read-only. `rebuild_share`, `max_columns` and
    `rebuild_min`: the store's (`RunColumns`)."""

    def __init__(
        self,
        size: int = 64,
        max_runs: int = 2_000_000,
        rebuild_share: float = 0.25,
        factory: sessionmaker[Session] | None = None,
        max_columns: int = 64,
        rebuild_min: int = 1000,
    ) -> None:
        self.size, self.max_runs = size, max_runs
        self.columns = RunColumns(rebuild_share, max_columns, rebuild_min)
        self.entries: OrderedDict[str, _Cached] = OrderedDict()  # the query's canonical JSON -> its table
        self.lock = threading.Lock()
        self.hits = self.misses = self.updates = 0
        # with a session factory, the tables asked are recorded (`TableQuery`) by one thread off the request path
        self.factory = factory
        self.recorded: dict[str, float] = {}  # query text -> when last recorded (monotonic)
        self._recorder = ThreadPoolExecutor(1, thread_name_prefix="table-queries") if factory is not None else None
        self.warmed = threading.Event()  # set once `warm` has returned

    def close(self) -> None:
        """Finish the recordings queued (at shutdown)."""
        if self._recorder is not None:
            self._recorder.shutdown(wait=True, cancel_futures=False)

    def warm(self, limit: int, stop: threading.Event | None = None) -> int:
        """Read the column store's jobs, then build the `limit` most recently asked tables (`TableQuery`, which
        reads their columns), newest first, without recording them as asked; stops early once `stop` is set.
        A query that no longer parses, or fails, is skipped with a warning. Returns how many were built; sets
        `warmed` when done."""
        built = 0
        try:
            if self.factory is None or limit <= 0:
                return 0
            with self.factory() as s:
                generation = repo.results_generation(s)
                if generation is not None:
                    self.columns.sync(s, generation)
                order = TableQuery.asked_at.desc()
                texts = list(s.scalars(select(TableQuery.query).order_by(order, TableQuery.key).limit(limit)))
            for text in texts:
                if stop is not None and stop.is_set():
                    break
                try:
                    q = json.loads(text)
                    conditions = [Condition(str(k), op, v) for k, op, v in q["filter"]]
                    with self.factory() as s:
                        self.rows(s, q["kind"], conditions, q["metric"], list(q["group_by"]), q["reduce"], False)
                    built += 1
                except (SQLAlchemyError, ValueError, KeyError, TypeError) as exc:
                    log.warning("results table not warmed (%s): %s", exc, text[:200])
            if built:
                # The tables and the store's vocabulary are long-lived: collected once here and then frozen
                # (`gc.freeze`, as the start-up does with the imports), the collector's next full pass does not
                # scan their objects (a seed per run) inside the first request that allocates enough to trigger it.
                gc.collect()
                gc.freeze()
            return built
        finally:
            self.warmed.set()

    def _asked(self, text: str, built: bool) -> None:
        """Queue the record that the table `text` was asked now: always when it was built, else at most every
        `RECORD_EVERY_S` (so serving a warm table writes nothing)."""
        if self._recorder is None:
            return
        now = time.monotonic()
        with self.lock:
            last = self.recorded.get(text)
            if not built and last is not None and now - last < RECORD_EVERY_S:
                return
            if len(self.recorded) >= 16 * KEEP_QUERIES:  # bounded: forgetting only costs a repeated record
                self.recorded.clear()
            self.recorded[text] = now
        try:
            self._recorder.submit(self._record, text)
        except RuntimeError:  # shut down: the server is stopping
            pass

    def _record(self, text: str) -> None:
        assert self.factory is not None
        key = hashlib.sha256(text.encode()).hexdigest()
        try:
            with self.factory.begin() as s:
                row = s.get(TableQuery, key)
                if row is None:
                    s.add(TableQuery(key=key, query=text, asked_at=utcnow()))
                else:
                    row.asked_at = utcnow()  # flushed before the cutoff's query (autoflush)
                oldest = select(TableQuery.asked_at).order_by(TableQuery.asked_at.desc()).offset(KEEP_QUERIES)
                cutoff = s.scalar(oldest.limit(1))
                if cutoff is not None:
                    s.execute(delete(TableQuery).where(TableQuery.asked_at <= cutoff))
        except SQLAlchemyError as exc:  # a hint for the next start-up: never worth failing a request over
            log.warning("results table query not recorded: %s", exc)

    def rows(
        self,
        session: Session,
        kind: str | None,
        conditions: list[Condition],
        metric: str,
        group_by: list[str],
        how: Reduce = "last",
        record: bool = True,
    ) -> list[dict[str, Any]]:
        """The table `table_rows` computes, from the cache where it is up to date. `record`: note it as asked
        (`TableQuery`: built again at the next start-up)."""
        generation = repo.results_generation(session)
        if generation is None:  # no counter: nothing can be cached
            with self.lock:
                self.misses += 1
            return table_rows(session, kind, conditions, metric, group_by, how)
        filters = [[c.key, c.op, c.value] for c in conditions]
        query = {"kind": kind, "filter": filters, "metric": metric, "group_by": list(group_by), "reduce": how}
        text = json.dumps(query, sort_keys=True, default=str)  # the cache's key, and what `warm` builds again
        with self.lock:
            cached = self.entries.get(text)
            hit = cached is not None and cached.generation == generation
            if cached is not None:
                self.entries.move_to_end(text)
                self.hits += hit
        if hit:
            assert cached is not None
            if record:
                self._asked(text, False)
            return cached.rows
        keys = _table_keys(kind, group_by)
        rest, scopes = _sweep_scope(conditions)
        scope = set(session.scalars(select(Job.id).where(*scopes))) if scopes else None
        terms = [(c.key, c.op, _equal_texts(c.value)) for c in rest]
        # The store reads in a transaction of its own, begun after the caller's: its snapshot is never older
        # than the generation the store holds (a caller's can be, when another request synced it meanwhile, and
        # a column read in it would then miss writes the store will not read again).
        with Session(bind=session.get_bind()) as own, self.columns.lock:  # one table at a time
            at = repo.results_generation(own)
            if at is None:  # the counter row went away meanwhile
                return table_rows(session, kind, conditions, metric, group_by, how)
            self.columns.sync(own, at)
            raw = self.columns.table(own, kind, terms, metric, keys, how, scope)
        generation = at
        rows = _with_fingerprints(session, raw, group_by, keys)
        with self.lock:
            if cached is None:
                self.misses += 1
            else:
                self.updates += 1
            self.entries[text] = _Cached(generation, rows)
            self.entries.move_to_end(text)
            while len(self.entries) > self.size or (
                len(self.entries) > 1 and sum(c.runs for c in self.entries.values()) > self.max_runs
            ):
                self.entries.popitem(last=False)
        if record:
            self._asked(text, cached is None)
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


def find_seed_keys(session: Session) -> list[str]:
    """The param keys a run's seed is read from, in precedence order: `seed`, then every `<stage>.seed` by key
    (`columns.seed_order`). A run's seed is the first of them it has; each is one indexed join of the table's
    query."""
    return seed_order(distinct_param_keys(session))


def _run_query(
    session: Session,
    kind: str | None,
    conditions: list[Condition],
    metric: str,
    keys: list[str],
    how: Reduce = "last",
    seed_keys: list[str] | None = None,
) -> Any:
    """The table's runs, one row each: (job id, the `keys`' param texts (null where missing), the run's
    `metric` reduced by `how`, its seed text) of the succeeded runs of `kind` that `conditions` admit. Per-run
    values are one `metric_summaries` row per run; the group-by, filter and seed params come from the index on
    params(key, job_id). `seed_keys`: the param keys a seed is read from (`find_seed_keys` when not given)."""
    conditions, scopes = _sweep_scope(conditions)
    values = _run_values(metric, how).subquery()
    if seed_keys is None:
        seed_keys = find_seed_keys(session)
    q = select(values.c.job_id).select_from(_DrivingJoin(values, Job, Job.id == values.c.job_id))
    q = q.where(Job.status == JobStatus.SUCCEEDED, *scopes)
    if kind:
        q = q.where(Job.kind == kind)
    joined: dict[str, Any] = {}
    for i, key in enumerate(dict.fromkeys([*keys, *(c.key for c in conditions), *seed_keys])):
        p = aliased(Param, name=f"p{i}")
        q = q.outerjoin(p, and_(p.job_id == values.c.job_id, p.key == key))
        joined[key] = p.value
    seeds = [joined[k] for k in seed_keys]
    seed: Any = func.coalesce(*seeds) if len(seeds) > 1 else seeds[0] if seeds else null()
    joined = {k: func.coalesce(v, "null") for k, v in joined.items()}  # a missing param is null
    for c in conditions:
        same = joined[c.key].in_(_equal_texts(c.value))
        q = q.where(same if c.op == "=" else ~same)
    gcols = [joined[g] for g in keys]
    return q.with_only_columns(values.c.job_id, *gcols, values.c.value, seed, maintain_column_froms=True)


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
