"""The results tables' column store: every succeeded job's kind, params and metric summaries as numpy columns in
memory, kept up to date with the database's results generation, from which any table is aggregated without a
join (`RunColumns.table`).

A table over 100,000 runs read from SQL costs one index seek per run and param (~350 ms on SQLite before any
Python runs); from columns it is a few vectorised passes. The columns are read lazily, one param key or metric
at a time from its covering index, the first time a table needs it, and the least recently used are dropped
beyond `max_columns`. After writes, only the jobs stamped above the store's generation are read again.

The semantics are `results.table_rows`' (the SQL reference, which the tests hold this to, row for row): a
missing param equals null, params compare by their stored JSON text (1 and 1.0 are two groups; a filter
value matches every text Python finds equal), a run's seed is its first seed key present, a null value is no
value, and the mean and std are exactly rounded sums (`math.fsum`) in the same order of operations."""

from __future__ import annotations

import json
import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db import repo
from service.db.models import Job, JobStatus, MetricSummary, Param

MISSING, NULL = 0, 1  # the codes of a missing param and of the text "null"
GONE = -1  # the kind code of a row whose job is no longer a succeeded run
BATCH = 5000  # ids per statement (bounds its parameters)


def summary_value(how: str) -> Any:
    """The SQL of a run's value from its `metric_summaries` row: `last` the value at the highest step (the first
    written of equal steps), `best` the largest, `mean` the mean."""
    return {
        "last": MetricSummary.last_value,
        "best": MetricSummary.best,
        "mean": MetricSummary.total / MetricSummary.count,
    }[how]


def _value(how: str, last: float | None, best: float | None, total: float | None, count: int | None) -> float:
    """`summary_value` computed in Python (on rows read whole); NaN where it is null."""
    if how == "last":
        value = last
    elif how == "best":
        value = best
    else:
        value = total / count if total is not None and count else None
    return math.nan if value is None else float(value)


def _placed(row_of: dict[str, int], job_ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """The rows of `job_ids` and a mask of those that have one (a job that is no succeeded run has none)."""
    at = np.array([-1 if r is None else r for r in map(row_of.get, job_ids)], dtype=np.int64)
    return at, at >= 0


def plain_rows(session: Session, query: Any) -> list[tuple[Any, ...]]:
    """The rows of a query of plain columns (texts and floats, which the driver returns as they are stored) as
    the driver's own tuples: no ORM loading and no result-row objects (a fifth of the fetch of a 100,000-run
    table). Executed through the session's connection, so in its transaction and with its bound parameters."""
    result = session.connection().execute(query)
    try:
        return list(result.cursor.fetchall()) if result.cursor is not None else []
    finally:
        result.close()


def distinct_param_keys(session: Session) -> list[str]:
    """Every param key, by one index seek each past the last (a loose index scan), not a scan of every row."""
    keys: list[str] = []
    last = None
    while True:
        after = select(Param.key).order_by(Param.key).limit(1)
        key = session.scalar(after if last is None else after.where(Param.key > last))
        if key is None:
            return keys
        keys.append(last := key)


def seed_order(keys: Any) -> list[str]:
    """The keys a run's seed is read from, in precedence order: `seed`, then every `<stage>.seed` by key."""
    return sorted((k for k in keys if k == "seed" or k.endswith(".seed")), key=lambda k: (k != "seed", k))


def sorted_seeds(seeds: list[Any]) -> list[Any]:
    """Seeds in order; of several types, by type and then value (1 and "1" cannot be compared)."""
    if len({type(x) for x in seeds}) > 1:
        return sorted(seeds, key=lambda x: (str(type(x)), x))
    return sorted(seeds)


def aggregate(values: np.ndarray) -> tuple[float, float]:
    """Mean and sample std (ddof 1; 0 for one value) of float64 `values`, each from an exactly rounded sum
    (`math.fsum`, so neither depends on the order of the values)."""
    n = len(values)
    mean = math.fsum(values.tolist()) / n
    if n < 2:
        return mean, 0.0
    d = values - mean
    return mean, math.sqrt(math.fsum((d * d).tolist()) / (n - 1))


class RunColumns:
    """The columns of every succeeded job (one row each, in the order they were read). Thread-safe: every
    public method holds `lock` (a table is aggregated under it, so a sync cannot move the arrays beneath it).
    The session given to `sync` and `table` must see the database at least as new as the generation the
    store holds (a transaction begun after its last sync): a column is read in it, and a write that an older
    snapshot misses would not be read again.

    `rebuild_share`, `rebuild_min`: more jobs written since the last sync than this share of the rows and
    than `rebuild_min`, and the store is read afresh rather than job by job. `max_columns`: the param and
    metric columns kept (those a table needs are kept while it is aggregated, whatever the bound)."""

    def __init__(self, rebuild_share: float = 0.25, max_columns: int = 64, rebuild_min: int = 1000) -> None:
        self.rebuild_share, self.max_columns, self.rebuild_min = rebuild_share, max_columns, rebuild_min
        self.lock = threading.RLock()
        self.loads = self.syncs = 0  # full reads and job-by-job syncs (for tests and health)
        self.generation: int | None = None  # the results generation the columns hold; None: not read
        self._reset()

    def _reset(self) -> None:
        self.n, self.capacity = 0, 0
        self.row_of: dict[str, int] = {}
        self.kinds: dict[str, int] = {}
        self.kind = np.zeros(0, np.int32)
        self.texts: list[str | None] = [None, "null"]  # code -> stored JSON text (MISSING has none)
        self.code_of: dict[str, int] = {"null": NULL}
        self.parsed = np.empty(2, dtype=object)  # code -> its parsed value, where parsed (`_parse`)
        self.is_parsed = np.array([True, True])
        self.as_int = np.zeros(2, np.int64)  # code -> its value where that is an int (not a bool) of 64 bits
        self.is_int = np.zeros(2, dtype=bool)
        self.keys: set[str] = set()  # every param key of the database (the seed keys come from these)
        self.params: OrderedDict[str, np.ndarray] = OrderedDict()  # key -> code per row (int32)
        # (metric key, reduction) -> the run's value per row (`summary_value`), NaN: none
        self.metrics: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()

    def summary(self) -> dict[str, Any]:
        """The runs held, the columns held and the results generation they are at (None: nothing read)."""
        return {"runs": self.n, "columns": len(self.params) + len(self.metrics), "generation": self.generation}

    # --- reading ----------------------------------------------------------------------------------------------

    def _code(self, text: str) -> int:
        code = self.code_of.get(text)
        if code is None:
            code = self.code_of[text] = len(self.texts)
            self.texts.append(text)
        return code

    def _grow(self, need: int) -> None:
        if need <= self.capacity:
            return
        cap = max(1024, need, 2 * self.capacity)

        def grown(a: np.ndarray, fill: Any) -> np.ndarray:
            b = np.full((cap, *a.shape[1:]), fill, dtype=a.dtype)
            b[: self.n] = a[: self.n]
            return b

        self.kind = grown(self.kind, GONE)
        self.params = OrderedDict((k, grown(c, MISSING)) for k, c in self.params.items())
        self.metrics = OrderedDict((k, grown(c, np.nan)) for k, c in self.metrics.items())
        self.capacity = cap

    def _row(self, job_id: str) -> int:
        row = self.row_of.get(job_id)
        if row is None:
            self._grow(self.n + 1)
            row = self.row_of[job_id] = self.n
            self.n += 1
        return row

    def _kind_code(self, kind: str) -> int:
        return self.kinds.setdefault(kind, len(self.kinds))

    def _load(self, session: Session, generation: int) -> None:
        """Read the succeeded jobs afresh (their columns are then read as tables need them)."""
        self._reset()
        rows = plain_rows(session, select(Job.id, Job.kind).where(Job.status == JobStatus.SUCCEEDED).order_by(Job.id))
        self._grow(len(rows))
        self.row_of = {r[0]: i for i, r in enumerate(rows)}
        self.n = len(rows)
        kinds = [r[1] for r in rows]
        for kind in sorted(set(kinds)):
            self._kind_code(kind)
        self.kind[: self.n] = list(map(self.kinds.__getitem__, kinds))
        self.keys = set(distinct_param_keys(session))
        self.generation = generation
        self.loads += 1

    def _param_column(self, session: Session, key: str) -> np.ndarray:
        col = self.params.get(key)
        if col is not None:
            self.params.move_to_end(key)
            return col
        col = np.full(self.capacity, MISSING, np.int32)
        rows = plain_rows(session, select(Param.job_id, Param.value).where(Param.key == key))
        if rows:
            job_ids, texts = zip(*rows, strict=True)
            codes = list(map(self.code_of.get, texts))
            if None in codes:  # texts new to the vocabulary: each coded once, then every row looked up again
                for text in sorted({t for c, t in zip(codes, texts, strict=True) if c is None}):
                    self._code(text)
                codes = list(map(self.code_of.get, texts))
            at, placed = _placed(self.row_of, job_ids)
            col[at[placed]] = np.array(codes, dtype=np.int32)[placed]
        self.params[key] = col
        return col

    def _metric_column(self, session: Session, key: str, how: str) -> np.ndarray:
        col = self.metrics.get((key, how))
        if col is not None:
            self.metrics.move_to_end((key, how))
            return col
        col = np.full(self.capacity, np.nan)
        rows = plain_rows(session, select(MetricSummary.job_id, summary_value(how)).where(MetricSummary.key == key))
        if rows:
            job_ids, values = zip(*rows, strict=True)
            at, placed = _placed(self.row_of, job_ids)
            col[at[placed]] = np.array(values, dtype=np.float64)[placed]  # a null value reads as NaN
        self.metrics[(key, how)] = col
        return col

    def _refresh(self, session: Session, job_ids: list[str]) -> None:
        """Read the jobs `job_ids` again: a job that succeeded gets (or keeps) its row with its params and
        metrics in every column held; any other loses its row's kind (it matches no table)."""
        for part in range(0, len(job_ids), BATCH):
            ids = job_ids[part : part + BATCH]
            status = dict.fromkeys(ids)  # ids of no job (deleted) stay None
            for jid, kind, st in plain_rows(session, select(Job.id, Job.kind, Job.status).where(Job.id.in_(ids))):
                status[jid] = (kind, st)
            live: list[int] = []
            for jid, found in status.items():
                if found is not None and found[1] == JobStatus.SUCCEEDED:
                    row = self._row(jid)
                    self.kind[row] = self._kind_code(found[0])
                    live.append(row)
                elif jid in self.row_of:
                    self.kind[self.row_of[jid]] = GONE
            if not live:
                continue
            for col in self.params.values():
                col[live] = MISSING
            for col in self.metrics.values():
                col[live] = np.nan
            for jid, key, text in plain_rows(
                session, select(Param.job_id, Param.key, Param.value).where(Param.job_id.in_(ids))
            ):
                self.keys.add(key)
                held = self.params.get(key)
                at = self.row_of.get(jid)
                if held is not None and at is not None and self.kind[at] != GONE:
                    held[at] = self._code(text)
            if self.metrics:
                reductions: dict[str, list[str]] = {}
                for key, how in self.metrics:
                    reductions.setdefault(key, []).append(how)
                q = select(MetricSummary.key, MetricSummary.job_id, MetricSummary.last_value, MetricSummary.best)
                q = q.add_columns(MetricSummary.total, MetricSummary.count)
                q = q.where(MetricSummary.job_id.in_(ids), MetricSummary.key.in_(sorted(reductions)))
                for key, jid, last, best, total, count in plain_rows(session, q):
                    at = self.row_of.get(jid)
                    if at is not None and self.kind[at] != GONE:
                        for how in reductions[key]:
                            self.metrics[(key, how)][at] = _value(how, last, best, total, count)

    def sync(self, session: Session, generation: int) -> None:
        """Bring the columns to `generation` (read in `session` before this call, so a write after it is read
        again at the next sync): afresh when nothing is held, the counter went back (another database) or
        many jobs changed, else the jobs written since the held generation alone."""
        with self.lock:
            if self.generation == generation:
                return
            if self.generation is None or generation < self.generation:
                self._load(session, generation)
                return
            changed = repo.jobs_written_since(session, self.generation)
            if len(changed) > max(self.rebuild_min, self.rebuild_share * self.n):
                self._load(session, generation)
                return
            self._refresh(session, changed)
            self.generation = generation
            self.syncs += 1

    # --- aggregating ------------------------------------------------------------------------------------------

    def _parse(self, codes: np.ndarray) -> None:
        """Parse the texts of `codes` not parsed yet (each text once, when first needed)."""
        if len(self.parsed) < len(self.texts):
            size = max(len(self.texts), 2 * len(self.parsed))

            def grown(a: np.ndarray, dtype: Any) -> np.ndarray:
                b = np.zeros(size, dtype=dtype)
                b[: len(a)] = a
                return b

            self.parsed, self.is_parsed = grown(self.parsed, object), grown(self.is_parsed, bool)
            self.as_int, self.is_int = grown(self.as_int, np.int64), grown(self.is_int, bool)
        todo = np.unique(codes[~self.is_parsed[codes]]) if len(codes) else codes
        if len(todo):  # one parse of them all: their texts are JSON values
            values = json.loads(f"[{','.join(self.texts[c] for c in todo.tolist())}]")
            for c, v in zip(todo.tolist(), values, strict=True):  # one by one: a list value stays one object
                self.parsed[c] = v
            ints = np.array([type(v) is int and -(2**63) <= v < 2**63 for v in values], dtype=bool)
            self.as_int[todo[ints]] = [v for v, i in zip(values, ints.tolist(), strict=True) if i]
            self.is_int[todo] = ints
        self.is_parsed[todo] = True

    def _seeds(self, codes: np.ndarray) -> list[Any]:
        """The seeds of `codes` in `sorted_seeds`' order, null ones left out; ints sorted by numpy."""
        codes = codes[codes > NULL]
        self._parse(codes)
        if self.is_int[codes].all():
            return list(np.sort(self.as_int[codes]).tolist())
        return sorted_seeds(self.parsed[codes].tolist())

    def table(
        self,
        session: Session,
        kind: str | None,
        conditions: Sequence[tuple[str, str, list[str]]],
        metric: str,
        keys: list[str],
        how: str,
        scope: set[str] | None = None,
    ) -> list[dict[str, Any]]:
        """One row per group of `keys` (param texts; missing = null), as `results.table_rows` computes before
        the fingerprints: the runs of `kind` with a `metric` value (reduced by `how`), admitted by
        `conditions` ((key, "=" or "!=", the texts that count as equal)) and, given `scope`, among those job
        ids. Rows in the order of the groups' texts."""
        with self.lock:
            n = self.n
            seed_keys = seed_order(self.keys)
            wanted = list(dict.fromkeys([*keys, *(c[0] for c in conditions), *seed_keys]))
            cols = {k: self._param_column(session, k) for k in wanted}
            values = self._metric_column(session, metric, how)[:n]
            self._evict(set(wanted), (metric, how))
            mask = ~np.isnan(values) & (self.kind[:n] != GONE)
            if kind is not None:
                mask &= self.kind[:n] == self.kinds.get(kind, GONE)
            if scope is not None:
                inside = np.zeros(n, dtype=bool)
                inside[[r for j in scope if (r := self.row_of.get(j)) is not None]] = True
                mask &= inside
            for key, op, texts in conditions:
                codes = _null_missing(cols[key][:n])
                same = np.isin(codes, [self.code_of[t] for t in texts if t in self.code_of])
                mask &= same if op == "=" else ~same
            rows = np.flatnonzero(mask)
            if not len(rows):
                return []
            inverse = np.zeros(len(rows), dtype=np.int64)
            # the groups' ids, one key at a time (the mixed radix stays below rows * codes)
            for c in (_null_missing(cols[k][rows]) for k in keys):
                _, inverse = np.unique(inverse * len(self.texts) + c, return_inverse=True)
            inverse = inverse.ravel()
            order = np.argsort(inverse, kind="stable")
            bounds = np.concatenate([[0], np.cumsum(np.bincount(inverse))])
            seed = np.zeros(len(rows), dtype=np.int32)
            for k in reversed(seed_keys):  # the first seed key present wins
                c = cols[k][rows]
                seed = np.where(c != MISSING, c, seed)
            seed, vals = seed[order], values[rows][order]
            firsts = rows[order][bounds[:-1]]  # a run of each group, whose texts are the group's
            group_texts = [[self.texts[c] or "null" for c in cols[k][firsts].tolist()] for k in keys]
            ends = bounds.tolist()
            out = []
            for g in range(len(ends) - 1):
                lo, hi = ends[g], ends[g + 1]
                group = tuple(t[g] for t in group_texts)
                mean, std = aggregate(vals[lo:hi])
                entry: dict[str, Any] = {k: json.loads(t) for k, t in zip(keys, group, strict=True)}
                seeds = self._seeds(seed[lo:hi])
                entry.update({"metric": metric, "mean": mean, "std": std, "n": hi - lo, "seeds": seeds})
                out.append((group, entry))
            out.sort(key=lambda te: te[0])
            return [entry for _, entry in out]

    def _evict(self, keep: set[str], metric: tuple[str, str]) -> None:
        while len(self.params) + len(self.metrics) > self.max_columns:
            params = [k for k in self.params if k not in keep]
            metrics = [k for k in self.metrics if k != metric]
            if params and (len(self.params) >= len(self.metrics) or not metrics):
                del self.params[params[0]]
            elif metrics:
                del self.metrics[metrics[0]]
            else:
                return


def _null_missing(codes: np.ndarray) -> np.ndarray:
    """Codes where a missing param reads as the text null (as the SQL's coalesce does)."""
    return np.where(codes == MISSING, NULL, codes)
