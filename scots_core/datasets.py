"""OGBench-format datasets: validation, episodes, the two loader views, H-step windows, normaliser.

File format (what `ogbench.load_dataset` reads): one npz with
    observations float32 [N, obs_dim]   actions float32 [N, act_dim]   terminals bool [N]
    qpos, qvel float32 [N, *] (optional; the simulator state before the row's action)
Each episode stores T+1 rows s_0..s_T with actions a_0..a_T; `terminals` is 1 on its last row only, so
a_T has no successor. The validation split is `<name>-val.npz` beside the train file.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from scots_core.atomic import atomic_write
from scots_core.errors import (
    CorruptFileError,
    DatasetError,
    DtypeError,
    EmptyDatasetError,
    EpisodeBoundaryError,
    MissingKeyError,
    NonFiniteError,
    ShapeError,
    UnexpectedKeyError,
)

REQUIRED_KEYS = ("observations", "actions", "terminals")
STATE_KEYS = ("qpos", "qvel")
FLOAT_KEYS = ("observations", "actions", "qpos", "qvel")
# A fixed timestamp for every archive member: same arrays -> byte-identical file.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def validate_arrays(arrays: Mapping[str, np.ndarray], source: str = "dataset") -> None:
    """Raise a typed `DatasetError` naming the key and the problem if `arrays` is not a valid dataset."""
    for key in REQUIRED_KEYS:
        if key not in arrays:
            raise MissingKeyError(key, "required array is missing", source)
    for key in arrays:
        if key not in REQUIRED_KEYS and key not in STATE_KEYS:
            allowed = ", ".join(REQUIRED_KEYS + STATE_KEYS)
            raise UnexpectedKeyError(key, f"unexpected array (allowed: {allowed})", source)
    if ("qpos" in arrays) != ("qvel" in arrays):
        missing = "qvel" if "qpos" in arrays else "qpos"
        raise MissingKeyError(missing, "qpos and qvel must be given together", source)

    for key, arr in arrays.items():
        if not isinstance(arr, np.ndarray):
            raise DtypeError(key, f"expected a numpy array, got {type(arr).__name__}", source)
        if key in FLOAT_KEYS:
            if arr.dtype.kind != "f":
                raise DtypeError(key, f"dtype {arr.dtype} is not floating point (expected float32)", source)
            if arr.ndim != 2:
                raise ShapeError(key, f"expected 2 dimensions [rows, dim], got shape {arr.shape}", source)
            if arr.shape[1] == 0:
                raise ShapeError(key, f"has zero columns (shape {arr.shape})", source)
    terminals = arrays["terminals"]
    if terminals.ndim != 1:
        raise ShapeError("terminals", f"expected 1 dimension [rows], got shape {terminals.shape}", source)
    if terminals.dtype != np.bool_:
        if terminals.dtype.kind not in "iuf":
            raise DtypeError("terminals", f"dtype {terminals.dtype} is not bool", source)
        if not np.isin(terminals, (0, 1)).all():
            raise DtypeError("terminals", "holds values other than 0 and 1", source)

    n = len(arrays["observations"])
    if n == 0:
        raise EmptyDatasetError("observations", "has no rows", source)
    for key, arr in arrays.items():
        if len(arr) != n:
            raise ShapeError(key, f"has {len(arr)} rows but observations has {n}", source)
    for key in FLOAT_KEYS:
        if key in arrays:
            finite = np.isfinite(arrays[key])
            if not finite.all():
                row = int(np.argwhere(~finite)[0, 0])
                raise NonFiniteError(key, f"holds NaN or inf (first at row {row})", source)

    term = terminals.astype(bool)
    if not term[-1]:
        raise EpisodeBoundaryError("terminals", "the last row is not terminal, so the last episode is open", source)
    ends = np.flatnonzero(term)
    starts = np.concatenate([[0], ends[:-1] + 1])
    short = np.flatnonzero(ends - starts < 1)
    if len(short):
        row = int(ends[short[0]])
        raise EpisodeBoundaryError(
            "terminals", f"episode ending at row {row} has a single row (an episode needs >= 2 rows)", source
        )


@dataclass(frozen=True, eq=False)
class Dataset:
    """An OGBench-format dataset held in memory (validated on construction)."""

    observations: np.ndarray
    actions: np.ndarray
    terminals: np.ndarray
    qpos: np.ndarray | None = None
    qvel: np.ndarray | None = None

    def __post_init__(self) -> None:
        validate_arrays(self.arrays())

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], source: str = "dataset") -> Dataset:
        """Validate, then store with the canonical dtypes (float32 arrays, bool terminals)."""
        validate_arrays(arrays, source)
        out = {k: np.ascontiguousarray(arrays[k], dtype=np.float32) for k in arrays if k != "terminals"}
        out["terminals"] = np.asarray(arrays["terminals"]).astype(bool)
        return cls(**out)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"observations": self.observations, "actions": self.actions, "terminals": self.terminals}
        if self.qpos is not None and self.qvel is not None:
            out["qpos"], out["qvel"] = self.qpos, self.qvel
        return out

    @property
    def num_rows(self) -> int:
        return len(self.observations)

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    # --- episodes -------------------------------------------------------------------------------
    @cached_property
    def episode_ends(self) -> np.ndarray:
        """Row index of the last (terminal) row of every episode, [E]."""
        return np.flatnonzero(self.terminals.astype(bool))

    @cached_property
    def episode_starts(self) -> np.ndarray:
        """Row index of the first row of every episode, [E]."""
        return np.concatenate([[0], self.episode_ends[:-1] + 1]).astype(np.int64)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def episode_lengths(self) -> np.ndarray:
        """Rows per episode (T+1), [E]."""
        return self.episode_ends - self.episode_starts + 1

    @cached_property
    def episode_ids(self) -> np.ndarray:
        """Episode index of every row, [N]."""
        return np.repeat(np.arange(self.num_episodes), self.episode_lengths)

    def episode(self, k: int) -> np.ndarray:
        """Observations of episode k, [T+1, obs_dim]."""
        return self.observations[self.episode_starts[k] : self.episode_ends[k] + 1]

    # --- OGBench loader views -------------------------------------------------------------------
    def regular_view(self) -> dict[str, np.ndarray]:
        """As `ogbench.load_dataset(compact_dataset=False)`: one row per transition with next_observations;
        `terminals` is 1 on the last transition of each episode."""
        is_term = self.terminals.astype(bool)
        ok = np.flatnonzero(~is_term)
        return {
            "observations": self.observations[ok],
            "actions": self.actions[ok],
            "next_observations": self.observations[ok + 1],
            "terminals": is_term[ok + 1].astype(np.float32),
        }

    def compact_view(self) -> dict[str, np.ndarray]:
        """As `ogbench.load_dataset(compact_dataset=True)`: every row kept, `valids` = 1 - terminals, and
        `terminals` is 1 on the last two rows of each episode."""
        term = self.terminals.astype(np.float32)
        shifted = np.concatenate([term[1:], [1.0]]).astype(np.float32)
        return {
            "observations": self.observations,
            "actions": self.actions,
            "terminals": np.minimum(term + shifted, 1.0),
            "valids": 1.0 - term,
        }

    # --- windows --------------------------------------------------------------------------------
    def window_starts(self, horizon: int) -> np.ndarray:
        """First row of every `horizon`-row window (stride 1) lying inside one episode, [W] int64."""
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        counts = np.maximum(self.episode_lengths - horizon + 1, 0)
        total = int(counts.sum())
        # offset within the episode = global position minus the position where that episode's run begins
        ep = np.repeat(np.arange(self.num_episodes), counts)
        run_begin = np.concatenate([[0], np.cumsum(counts)[:-1]])
        offset = np.arange(total) - run_begin[ep]
        return (self.episode_starts[ep] + offset).astype(np.int64)

    def window_displacement(self, starts: np.ndarray, horizon: int) -> np.ndarray:
        """xy distance between the first and the last state of the `horizon`-row windows at `starts`, [W]."""
        xy = self.observations[:, :2]
        return np.linalg.norm(xy[starts + horizon - 1] - xy[starts], axis=1)

    def windows(self, horizon: int, key: str = "observations", starts: np.ndarray | None = None) -> np.ndarray:
        """Stack of windows [W, horizon, dim] of the given array (a copy)."""
        arr = self.arrays()[key]
        if starts is None:
            starts = self.window_starts(horizon)
        return arr[starts[:, None] + np.arange(horizon)[None, :]]


def concat(datasets: Sequence[Dataset]) -> Dataset:
    """Concatenate datasets episode-wise (they must agree on keys and dims)."""
    if not datasets:
        raise EmptyDatasetError(None, "nothing to concatenate")
    keys = datasets[0].arrays().keys()
    for d in datasets[1:]:
        if d.arrays().keys() != keys:
            raise DatasetError(None, "datasets to concatenate have different keys")
    return Dataset(**{k: np.concatenate([d.arrays()[k] for d in datasets]) for k in keys})


@dataclass(frozen=True, eq=False)
class XYSupport:
    """Where a dataset's states lie: in xy, a grid of `resolution`-unit squares, True where >= 1 state falls;
    optionally also a per-dimension range of further state dimensions (`box_dims`, e.g. the ant's torso height
    and joint angles), [lo, hi] = the data's `q`, 1 - `q` quantiles.

    Real pointmaze/antmaze states never enter a wall, so a generated state in an empty square (inside a wall,
    or across a corner no trajectory ever cut) is one the simulator cannot hold; an ant state whose torso height
    or a joint angle leaves the range the data ever showed is a posture the data never had."""

    origin: np.ndarray  # [2] xy of the grid's lower corner
    resolution: float
    occupied: np.ndarray  # [nx, ny] bool
    box_dims: tuple[int, ...] = ()
    box_lo: np.ndarray | None = None  # [len(box_dims)]
    box_hi: np.ndarray | None = None

    @classmethod
    def fit(
        cls, states: np.ndarray, resolution: float, box_dims: tuple[int, ...] = (), quantile: float = 0.0
    ) -> XYSupport:
        """From states [N, D >= 2] (xy first); `box_dims` and `quantile` as in the class docstring."""
        if resolution <= 0:
            raise ValueError(f"support resolution must be > 0, got {resolution}")
        states = np.asarray(states, np.float64)
        xy = states[..., :2].reshape(-1, 2)
        origin = xy.min(0) - resolution
        shape = np.floor((xy.max(0) + resolution - origin) / resolution).astype(np.int64) + 1
        occupied = np.zeros(tuple(shape), dtype=bool)
        ij = np.floor((xy - origin) / resolution).astype(np.int64)
        occupied[ij[:, 0], ij[:, 1]] = True
        if not box_dims:
            return cls(origin=origin, resolution=float(resolution), occupied=occupied)
        flat = states.reshape(-1, states.shape[-1])
        if max(box_dims) >= flat.shape[1]:
            raise ValueError(f"support box dims {box_dims} do not fit {flat.shape[1]}-d states")
        cols = flat[:, list(box_dims)]
        lo, hi = np.quantile(cols, [quantile, 1.0 - quantile], axis=0)
        return cls(origin, float(resolution), occupied, tuple(int(d) for d in box_dims), lo, hi)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """[..., 2] -> [...] bool: the point's square holds a dataset state (False off the grid)."""
        ij = np.floor((np.asarray(xy, np.float64) - self.origin) / self.resolution).astype(np.int64)
        shape = np.asarray(self.occupied.shape)
        on_grid = ((ij >= 0) & (ij < shape)).all(-1)
        ij = np.clip(ij, 0, shape - 1)
        return on_grid & self.occupied[ij[..., 0], ij[..., 1]]

    @cached_property
    def _nearest_occupied(self) -> np.ndarray:
        """[2, nx, ny]: for every grid square, the index of the nearest occupied one (itself if occupied)."""
        if not self.occupied.any():
            raise ValueError("an xy support with no occupied square has no nearest point")
        from scipy import ndimage  # here: scipy's import is not paid by every user of this module

        _, idx = ndimage.distance_transform_edt(~self.occupied, return_indices=True)
        return np.asarray(idx)

    def project(self, xy: np.ndarray) -> np.ndarray:
        """[..., 2] -> [..., 2]: points inside the support unchanged; every other point moved to the closest point
        of the nearest occupied square (nearest by square centres; a point off the grid from the grid's edge)."""
        xy = np.asarray(xy, np.float64)
        shape = np.asarray(self.occupied.shape)
        ij = np.clip(np.floor((xy - self.origin) / self.resolution).astype(np.int64), 0, shape - 1)
        near = self._nearest_occupied[:, ij[..., 0], ij[..., 1]]  # [2, ...]
        lo = self.origin + np.moveaxis(near, 0, -1) * self.resolution
        eps = 0.01 * self.resolution  # inside the square by a margin float32 round trips (normalised units) keep
        moved = np.clip(xy, lo + eps, lo + self.resolution - eps)
        return np.where(self.contains(xy)[..., None], xy, moved)

    def path_outside_fraction(self, paths: np.ndarray) -> np.ndarray:
        """[B, T, 2] xy polylines -> [B]: the fraction of each path's length that lies outside the xy support,
        read at points every half grid square along the path, so a long jump across an empty square counts
        as much as the points put there. A path of zero length is judged by its one point."""
        paths = np.asarray(paths, np.float64)
        h = self.resolution / 2
        out = np.empty(len(paths))
        for b, path in enumerate(paths):
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=-1))])
            s = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / h)) + 1))
            pts = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=-1)
            out[b] = 1.0 - self.contains(pts).mean()
        return out

    def contains_states(self, states: np.ndarray) -> np.ndarray:
        """[..., D] -> [...] bool: inside the xy support and, with a box, inside the box in every box dim."""
        ok = self.contains(states[..., :2])
        if self.box_dims and self.box_lo is not None and self.box_hi is not None:
            cols = np.asarray(states)[..., list(self.box_dims)]
            tol = 1e-6 * (1.0 + np.maximum(np.abs(self.box_lo), np.abs(self.box_hi)))  # float32 states
            ok &= ((cols >= self.box_lo - tol) & (cols <= self.box_hi + tol)).all(-1)
        return ok


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension Gaussian normaliser; a std of 0 is replaced by 1."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> Normalizer:
        x64 = np.asarray(x, dtype=np.float64).reshape(-1, x.shape[-1])
        std = x64.std(axis=0)
        std[std == 0] = 1.0
        return cls(mean=x64.mean(axis=0).astype(np.float32), std=std.astype(np.float32))

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean) / self.std).astype(np.float32)

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        return (x * self.std + self.mean).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Sequence[float]]) -> Normalizer:
        return cls(mean=np.asarray(d["mean"], np.float32), std=np.asarray(d["std"], np.float32))


# --- files --------------------------------------------------------------------------------------
def load_npz(path: str | os.PathLike[str]) -> Dataset:
    """Read and validate an OGBench npz. Raises `CorruptFileError` or another `DatasetError`."""
    path = Path(path)
    source = path.name
    if not path.is_file():
        raise CorruptFileError(None, f"no such file: {path}", source)
    if path.stat().st_size == 0:
        raise CorruptFileError(None, "file is empty (0 bytes)", source)
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise CorruptFileError(None, "not an npz archive (a bare .npy array?)", source)
        with loaded as npz:
            arrays = {}
            for key in npz.files:
                try:
                    arrays[key.removesuffix(".npy")] = npz[key]
                except ValueError as exc:  # object arrays need pickle, which we never allow
                    raise DtypeError(key, f"cannot be read without pickle ({exc})", source) from exc
    except DatasetError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise CorruptFileError(None, f"not a readable npz archive (truncated or not npz): {exc}", source) from exc
    return Dataset.from_arrays(arrays, source)


def save_npz(path: str | os.PathLike[str], dataset: Dataset, compress: bool = False) -> Path:
    """Write atomically (temp file + rename) and deterministically (fixed member timestamps)."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED

    def write(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as zf:
            for key, arr in dataset.arrays().items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_EPOCH)
                info.compress_type = method
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getbuffer())

    return atomic_write(path, write)


def val_path(train_path: str | os.PathLike[str]) -> Path:
    """`DIR/name.npz` -> `DIR/name-val.npz`."""
    p = Path(train_path)
    return p.with_name(p.name.removesuffix(".npz") + "-val.npz")
