from __future__ import annotations

import hashlib
import re

import numpy as np
import ogbench
import pytest

from scots_core.datasets import Dataset, Normalizer, XYSupport, concat, load_npz, save_npz, val_path
from scots_core.errors import (
    CorruptFileError,
    DtypeError,
    EmptyDatasetError,
    EpisodeBoundaryError,
    MissingKeyError,
    NonFiniteError,
    ShapeError,
    UnexpectedKeyError,
)


def tiny(lengths=(5, 3), obs_dim=2, with_state=True) -> dict[str, np.ndarray]:
    n = sum(lengths)
    terminals = np.zeros(n, bool)
    terminals[np.cumsum(lengths) - 1] = True
    arrays = {
        "observations": np.arange(n * obs_dim, dtype=np.float32).reshape(n, obs_dim),
        "actions": np.ones((n, 2), np.float32),
        "terminals": terminals,
    }
    if with_state:
        arrays["qpos"] = arrays["observations"].copy()
        arrays["qvel"] = np.zeros((n, 2), np.float32)
    return arrays


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_episodes_and_windows_of_hand_built_dataset():
    ds = Dataset.from_arrays(tiny((5, 3)))
    assert ds.episode_starts.tolist() == [0, 5]
    assert ds.episode_ends.tolist() == [4, 7]
    assert ds.episode_lengths.tolist() == [5, 3]
    assert ds.episode_ids.tolist() == [0, 0, 0, 0, 0, 1, 1, 1]
    # H=3: episode 0 has rows 0..4 -> starts 0,1,2; episode 1 rows 5..7 -> start 5
    assert ds.window_starts(3).tolist() == [0, 1, 2, 5]
    assert ds.window_starts(4).tolist() == [0, 1]
    assert ds.window_starts(6).tolist() == []
    w = ds.windows(3)
    assert w.shape == (4, 3, 2)
    np.testing.assert_array_equal(w[3], ds.observations[5:8])
    # no window crosses an episode: every window's episode id is constant
    ids = ds.episode_ids[ds.window_starts(3)[:, None] + np.arange(3)]
    assert (ids == ids[:, :1]).all()


def test_window_displacement_is_xy_distance_first_to_last():
    arrays = tiny((4,))
    arrays["observations"] = np.array([[0, 0], [3, 0], [3, 4], [3, 4]], np.float32)
    ds = Dataset.from_arrays(arrays)
    np.testing.assert_allclose(ds.window_displacement(ds.window_starts(3), 3), [5.0, 4.0])
    np.testing.assert_allclose(ds.window_displacement(ds.window_starts(2), 2), [3.0, 4.0, 0.0])


def test_xy_support_marks_the_visited_squares():
    sup = XYSupport.fit(np.array([[0.0, 0.0], [0.25, 0.0], [1.0, 1.0]]), resolution=0.5)
    # squares of side 0.5 from origin = min - res = (-0.5, -0.5): (0, 0) and (0.25, 0) share square (1, 1)
    np.testing.assert_allclose(sup.origin, [-0.5, -0.5])
    assert sup.occupied.shape == (5, 5) and sup.occupied.sum() == 2
    inside = sup.contains(np.array([[0.1, 0.1], [0.49, 0.3], [1.2, 1.4], [0.6, 0.1], [-3.0, 0.0], [9.0, 9.0]]))
    assert inside.tolist() == [True, True, True, False, False, False]
    assert sup.contains(np.zeros((3, 4, 2))).shape == (3, 4)
    with pytest.raises(ValueError, match="resolution"):
        XYSupport.fit(np.zeros((2, 2)), 0.0)


def test_xy_support_projection_moves_outside_points_into_the_nearest_supported_square():
    # squares of side 0.5 from origin (-0.5, -0.5) on a 5 x 3 grid; occupied: [0, 0.5)^2 and [1.0, 1.5) x [0, 0.5)
    sup = XYSupport.fit(np.array([[0.0, 0.0], [1.0, 0.0]]), resolution=0.5)
    assert sup.occupied.shape == (5, 3) and sup.occupied.sum() == 2
    pts = np.array([[0.3, 0.2], [0.4, 2.0], [1.9, 0.3], [-7.0, 0.1], [1.2, 0.2], [0.7, 0.45]])
    out = sup.project(pts)
    eps = 0.01 * 0.5  # the margin inside the square
    np.testing.assert_array_equal(out[[0, 4]], pts[[0, 4]])  # inside: unchanged
    np.testing.assert_allclose(out[1], [0.4, 0.5 - eps])  # above the first square (off the grid): onto its top
    np.testing.assert_allclose(out[2], [1.5 - eps, 0.3])  # right of the second: onto its right edge
    np.testing.assert_allclose(out[3], [0.0 + eps, 0.1])  # far left, off the grid: onto the first's left edge
    # in the empty square between the two, 1 square from each: onto the facing edge of one of them
    assert np.allclose(out[5], [0.5 - eps, 0.45]) or np.allclose(out[5], [1.0 + eps, 0.45])
    assert sup.contains(out).all()
    assert sup.project(np.zeros((3, 4, 2))).shape == (3, 4, 2)
    with pytest.raises(ValueError, match="no occupied square"):
        XYSupport(np.zeros(2), 0.5, np.zeros((2, 2), bool)).project(np.zeros(2))


def test_views_match_ogbench_loader(tmp_path, stitch_small):
    _, ds = stitch_small
    path = save_npz(tmp_path / "d.npz", ds)
    for compact, view in ((False, ds.regular_view()), (True, ds.compact_view())):
        ref = ogbench.load_dataset(str(path), compact_dataset=compact)
        assert sorted(ref) == sorted(view)
        for key in ref:
            np.testing.assert_array_equal(ref[key], view[key], err_msg=key)
    regular = ds.regular_view()
    assert len(regular["observations"]) == 12 * 200  # T transitions per episode
    assert regular["terminals"].sum() == 12


def test_save_is_deterministic_atomic_and_round_trips(tmp_path):
    ds = Dataset.from_arrays(tiny())
    a = save_npz(tmp_path / "a.npz", ds)
    b = save_npz(tmp_path / "b.npz", ds)
    assert sha(a) == sha(b)
    assert not list(tmp_path.glob("*.tmp"))
    back = load_npz(a)
    for key, arr in ds.arrays().items():
        np.testing.assert_array_equal(arr, back.arrays()[key])
        assert back.arrays()[key].dtype == arr.dtype
    assert val_path(a).name == "a-val.npz"


def test_concat_and_normalizer():
    a, b = Dataset.from_arrays(tiny((5, 3))), Dataset.from_arrays(tiny((4,)))
    c = concat([a, b])
    assert c.episode_lengths.tolist() == [5, 3, 4]
    x = np.array([[1.0, 5.0], [3.0, 5.0]], np.float32)
    norm = Normalizer.fit(x)
    np.testing.assert_allclose(norm.mean, [2.0, 5.0])
    np.testing.assert_allclose(norm.std, [1.0, 1.0])  # second dim has std 0 -> replaced by 1
    np.testing.assert_allclose(norm.normalize(x), [[-1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(norm.unnormalize(norm.normalize(x)), x)
    assert Normalizer.from_dict(norm.to_dict()).std.tolist() == [1.0, 1.0]


# --- bad input: every case gets a typed error whose message names the key and the problem ----------
def _bad(mutate):
    arrays = tiny()
    mutate(arrays)
    return arrays


BAD_ARRAYS = [
    ("missing", lambda a: a.pop("actions"), MissingKeyError, "'actions': required array is missing"),
    (
        "extra",
        lambda a: a.update(rewards=np.zeros(8, np.float32)),
        UnexpectedKeyError,
        "'rewards': unexpected",
    ),
    ("qpos alone", lambda a: a.pop("qvel"), MissingKeyError, "'qvel': qpos and qvel must be given together"),
    (
        "length mismatch",
        lambda a: a.update(actions=np.ones((7, 2), np.float32)),
        ShapeError,
        "'actions': has 7 rows but observations has 8",
    ),
    (
        "1-d observations",
        lambda a: a.update(observations=np.zeros(8, np.float32)),
        ShapeError,
        "'observations': expected 2 dimensions",
    ),
    (
        "int observations",
        lambda a: a.update(observations=np.zeros((8, 2), np.int64)),
        DtypeError,
        "'observations': dtype int64 is not floating point",
    ),
    (
        "string terminals",
        lambda a: a.update(terminals=np.array(["x"] * 8)),
        DtypeError,
        "'terminals': dtype <U1 is not bool",
    ),
    (
        "terminals not 0/1",
        lambda a: a.update(terminals=np.array([0, 0, 0, 0, 2, 0, 0, 1])),
        DtypeError,
        "'terminals': holds values other than 0 and 1",
    ),
    (
        "nan",
        lambda a: a["observations"].__setitem__((3, 1), np.nan),
        NonFiniteError,
        "'observations': holds NaN",
    ),
    (
        "inf",
        lambda a: a["actions"].__setitem__((6, 0), np.inf),
        NonFiniteError,
        "'actions': holds NaN or inf (first at row 6)",
    ),
    (
        "open last episode",
        lambda a: a["terminals"].__setitem__(7, False),
        EpisodeBoundaryError,
        "'terminals': the last row is not terminal",
    ),
    (
        "single-row episode",
        lambda a: a["terminals"].__setitem__(5, True),
        EpisodeBoundaryError,
        "'terminals': episode ending at row 5 has a single row",
    ),
]


@pytest.mark.parametrize(("case", "mutate", "error", "message"), BAD_ARRAYS, ids=[c[0] for c in BAD_ARRAYS])
def test_bad_arrays_raise_typed_errors(tmp_path, case, mutate, error, message):
    arrays = _bad(mutate)
    with pytest.raises(error) as info:
        Dataset.from_arrays(arrays, source="bad.npz")
    assert message in str(info.value)
    assert str(info.value).startswith("bad.npz: key ")
    # the same through a file on disk
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(error) as info:
        load_npz(path)
    assert message in str(info.value)


def test_empty_arrays(tmp_path):
    arrays = {k: v[:0] for k, v in tiny().items()}
    with pytest.raises(EmptyDatasetError, match="'observations': has no rows"):
        Dataset.from_arrays(arrays)


def test_corrupt_files(tmp_path):
    good = save_npz(tmp_path / "good.npz", Dataset.from_arrays(tiny()))
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    with pytest.raises(CorruptFileError, match=re.escape("empty.npz: file: file is empty")):
        load_npz(empty)
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CorruptFileError, match=re.escape("trunc.npz: file: not a readable npz archive")):
        load_npz(truncated)
    text = tmp_path / "text.npz"
    text.write_text("observations,actions\n1,2\n")
    with pytest.raises(CorruptFileError, match="not a readable npz archive"):
        load_npz(text)
    bare = tmp_path / "bare.npz"
    with bare.open("wb") as fh:
        np.save(fh, np.zeros(3))
    with pytest.raises(CorruptFileError, match=re.escape("bare .npy")):
        load_npz(bare)
    with pytest.raises(CorruptFileError, match="no such file"):
        load_npz(tmp_path / "missing.npz")


def test_pickled_object_array_is_refused(tmp_path):
    arrays = tiny()
    arrays["observations"] = np.array([object()] * 8)
    path = tmp_path / "obj.npz"
    np.savez(path, **arrays)
    with pytest.raises(DtypeError, match="'observations': cannot be read without pickle"):
        load_npz(path)
