"""jaxcal.io: pose files in every format, units, inversion, quaternion orders, bad input."""

import json
import os
import pickle
import sys
import zipfile

import numpy as np
import pytest

from helpers import se3_inverse_np as inverse
from jaxcal import io
from jaxcal.io import PoseFileError
from jaxcal.io._load import read_pose_table

R11 = [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]


def random_poses(n, seed=0, scale=500.0):
    rng = np.random.default_rng(seed)
    T = np.zeros((n, 4, 4))
    for i in range(n):
        Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
        Q = Q * np.sign(np.diag(R))
        if np.linalg.det(Q) < 0:
            Q[:, 0] = -Q[:, 0]
        T[i, :3, :3] = Q
    T[:, :3, 3] = scale * rng.normal(size=(n, 3))
    T[:, 3, 3] = 1.0
    return T


def quat_wxyz(R):
    """Reference quaternion (w >= 0) of a rotation matrix, NumPy only."""
    w = 0.5 * np.sqrt(max(0.0, 1 + np.trace(R)))
    x = 0.5 * np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) * np.sign(R[2, 1] - R[1, 2])
    y = 0.5 * np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) * np.sign(R[0, 2] - R[2, 0])
    z = 0.5 * np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) * np.sign(R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])


def num(v):
    return repr(float(v))


def write(path, text):
    path.write_text(text)
    return path


T5 = random_poses(5)


# ---------------------------------------------------------------------------------------
# Round trips


ROUND_TRIPS = [
    ("poses.npy", {}),
    ("poses.npz", {}),
    ("poses.txt", {}),
    ("poses.txt", {"layout": "rows"}),
    ("poses.csv", {}),
    ("poses.csv", {"quaternion_order": "xyzw"}),
    ("poses.csv", {"rotation": "rvec"}),
    ("poses.csv", {"rotation": "matrix"}),
    ("poses.json", {}),
    ("poses.json", {"rotation": "quaternion"}),
    ("poses.json", {"rotation": "quaternion", "quaternion_order": "xyzw"}),
    ("poses.json", {"rotation": "rvec"}),
    ("poses.yaml", {}),
    ("poses.yml", {"rotation": "quaternion", "quaternion_order": "xyzw"}),
]


@pytest.mark.parametrize(("name", "options"), ROUND_TRIPS)
def test_round_trip(tmp_path, name, options):
    path = io.save_poses(tmp_path / name, T5, **options)
    assert path.exists()
    T = io.load_poses(path)
    assert T.dtype == np.float64 and T.shape == (5, 4, 4)
    np.testing.assert_allclose(T, T5, rtol=0, atol=1e-12)
    assert [p.name for p in tmp_path.iterdir()] == [name]  # no temporary file left


def test_matrix_formats_are_exact(tmp_path):
    for name in ("a.npy", "a.txt", "a.json", "a.yaml"):
        assert np.array_equal(io.load_poses(io.save_poses(tmp_path / name, T5)), T5)


def test_single_pose_and_format_override(tmp_path):
    path = io.save_poses(tmp_path / "pose.log", T5[2], format="txt")
    T = io.load_poses(path, format="txt")
    assert T.shape == (1, 4, 4)
    np.testing.assert_array_equal(T[0], T5[2])
    with pytest.raises(ValueError, match="cannot tell the format"):
        io.load_poses(path)
    with pytest.raises(ValueError, match="format must be one of"):
        io.load_poses(path, format="xml")


def test_loaders_never_return_float32_without_x64(tmp_path):
    import jax

    path = io.save_poses(tmp_path / "p.csv", T5)
    with jax.enable_x64(False):
        T = io.load_poses(path)
    assert T.dtype == np.float64
    np.testing.assert_allclose(T, T5, rtol=0, atol=1e-12)


def test_rows_layouts_12_and_16(tmp_path):
    rows16 = "\n".join(" ".join(map(num, M.ravel())) for M in T5)
    rows12 = "\n".join(" ".join(map(num, M[:3].ravel())) for M in T5)
    np.testing.assert_array_equal(io.load_poses(write(tmp_path / "a.txt", rows16)), T5)
    np.testing.assert_array_equal(io.load_poses(write(tmp_path / "b.txt", rows12)), T5)
    # commas and tabs are separators too
    np.testing.assert_array_equal(
        io.load_poses(write(tmp_path / "c.txt", rows16.replace(" ", ",\t"))), T5
    )


def test_blocks_with_count_line_and_comments(tmp_path):
    # the layout of tabb_ds1/robot_cali.txt: count, then 4x4 blocks with trailing spaces
    lines = ["# robot poses", "2"]
    for M in T5[:2]:
        lines += [" ".join(num(v) for v in row) + " " for row in M] + [""]
    lines[3] += "  # inline comment"
    T = io.load_poses(write(tmp_path / "robot.txt", "\n".join(lines)))
    np.testing.assert_array_equal(T, T5[:2])
    # blocks need no blank lines between them
    text = "\n".join(" ".join(num(v) for v in row) for M in T5 for row in M)
    np.testing.assert_array_equal(io.load_poses(write(tmp_path / "b.txt", text)), T5)


def test_npz_key(tmp_path):
    np.savez(tmp_path / "two.npz", A=T5, B=T5[:2])
    np.testing.assert_array_equal(io.load_poses(tmp_path / "two.npz", key="B"), T5[:2])
    with pytest.raises(
        PoseFileError,
        match=r"two\.npz: holds 2 arrays; choose one with key= \(available: \['A', 'B'\]\)",
    ):
        io.load_poses(tmp_path / "two.npz")
    with pytest.raises(
        PoseFileError, match=r"two\.npz: no array named 'C' \(available: \['A', 'B'\]\)"
    ):
        io.load_poses(tmp_path / "two.npz", key="C")
    with pytest.raises(ValueError, match="key= selects"):
        io.load_poses(io.save_poses(tmp_path / "p.txt", T5), key="A")


# ---------------------------------------------------------------------------------------
# Units and inversion


def test_units_conversion(tmp_path):
    path = io.save_poses(tmp_path / "mm.json", T5, units="mm")
    assert json.loads(path.read_text())["units"] == "mm"
    np.testing.assert_array_equal(io.load_poses(path), T5)  # default: keep the numbers
    m = io.load_poses(path, to_units="m")
    np.testing.assert_array_equal(m[:, :3, :3], T5[:, :3, :3])
    np.testing.assert_array_equal(m[:, :3, 3], T5[:, :3, 3] / 1000)
    with pytest.raises(
        PoseFileError, match=r"mm\.json: the file declares units 'mm' but units='m'"
    ):
        io.load_poses(path, units="m")

    txt = io.save_poses(tmp_path / "m.txt", m)
    back = io.load_poses(txt, units="m", to_units="mm")
    np.testing.assert_allclose(back, T5, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(io.load_poses(txt, units="metres", to_units="m"), m)
    with pytest.raises(ValueError, match="needs the file's unit; pass units="):
        io.load_poses(txt, to_units="mm")
    with pytest.raises(ValueError, match=r"units must be one of \['m', 'mm'\]"):
        io.load_poses(txt, units="inch", to_units="mm")
    with pytest.raises(ValueError, match="cannot record units"):
        io.save_poses(tmp_path / "x.csv", T5, units="mm")


@pytest.mark.parametrize("name", ["p.npy", "p.txt", "p.csv", "p.json"])
def test_invert(tmp_path, name):
    path = io.save_poses(tmp_path / name, T5)
    Ti = io.load_poses(path, invert=True)
    np.testing.assert_allclose(Ti, inverse(T5), rtol=0, atol=1e-12)
    np.testing.assert_allclose(Ti @ T5, np.broadcast_to(np.eye(4), T5.shape), atol=1e-12)


def test_invert_after_units(tmp_path):
    path = io.save_poses(tmp_path / "p.json", T5, units="mm")
    Ti = io.load_poses(path, to_units="m", invert=True)
    Tm = T5.copy()
    Tm[:, :3, 3] /= 1000
    np.testing.assert_allclose(Ti, inverse(Tm), rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------
# Quaternion orders and columns


def quaternion_table(T, header, order):
    lines = [",".join(header)]
    for M in T:
        w, x, y, z = quat_wxyz(M[:3, :3])
        comps = {"w": w, "x": x, "y": y, "z": z}
        q = [comps[c] for c in order]
        lines.append(",".join(repr(float(v)) for v in [*M[:3, 3], *q]))
    return "\n".join(lines) + "\n"


def test_named_quaternion_columns_in_any_order(tmp_path):
    wxyz = write(
        tmp_path / "wxyz.csv", quaternion_table(T5, ["x", "y", "z", "qw", "qx", "qy", "qz"], "wxyz")
    )
    xyzw = write(
        tmp_path / "xyzw.csv",
        quaternion_table(T5, ["tx", "ty", "tz", "qx", "qy", "qz", "qw"], "xyzw"),
    )
    odd = write(
        tmp_path / "odd.csv", quaternion_table(T5, ["X", "Y", "Z", "QZ", "QW", "QY", "QX"], "zwyx")
    )
    for p in (wxyz, xyzw, odd):
        np.testing.assert_allclose(io.load_poses(p), T5, rtol=0, atol=1e-12)
    # the names decide; an order that contradicts them is an error
    assert np.allclose(io.load_poses(xyzw, quaternion_order="xyzw"), T5, atol=1e-12)
    with pytest.raises(
        PoseFileError, match=r"xyzw\.csv line 1 \(header\): quaternion_order='wxyz' contradicts"
    ):
        io.load_poses(xyzw, quaternion_order="wxyz")


def test_generic_quaternion_columns_need_an_order(tmp_path):
    a = write(
        tmp_path / "a.csv", quaternion_table(T5, ["x", "y", "z", "q0", "q1", "q2", "q3"], "wxyz")
    )
    b = write(
        tmp_path / "b.csv", quaternion_table(T5, ["x", "y", "z", "q0", "q1", "q2", "q3"], "xyzw")
    )
    np.testing.assert_allclose(io.load_poses(a, quaternion_order="wxyz"), T5, atol=1e-12)
    np.testing.assert_allclose(io.load_poses(b, quaternion_order="xyzw"), T5, atol=1e-12)
    with pytest.raises(
        PoseFileError, match=r"a\.csv line 1 \(header\): columns q0\.\.q3 do not say"
    ):
        io.load_poses(a)
    with pytest.raises(ValueError, match="quaternion_order must be 'wxyz'"):
        io.load_poses(a, quaternion_order="xwyz")


def test_quaternions_are_normalised(tmp_path):
    text = quaternion_table(T5, ["x", "y", "z", "qw", "qx", "qy", "qz"], "wxyz")
    lines = text.splitlines()
    for k in range(1, len(lines)):  # scale every quaternion by 1.0005: inside the tolerance
        v = lines[k].split(",")
        lines[k] = ",".join(v[:3] + [repr(float(c) * 1.0005) for c in v[3:]])
    T = io.load_poses(write(tmp_path / "q.csv", "\n".join(lines)))
    np.testing.assert_allclose(T, T5, atol=1e-12)


def test_json_quaternion_orders(tmp_path):
    recs_wxyz, recs_xyzw, recs_named = [], [], []
    for M in T5:
        q = quat_wxyz(M[:3, :3])
        t = M[:3, 3].tolist()
        recs_wxyz.append({"translation": t, "quaternion": q.tolist()})
        recs_xyzw.append(
            {"translation": t, "quaternion": [*q[1:], q[0]], "quaternion_order": "xyzw"}
        )
        recs_named.append(
            {
                "position": dict(zip("xyz", t, strict=True)),
                "orientation": dict(zip("xyzw", [*q[1:], q[0]], strict=True)),
            }
        )
    a = write(tmp_path / "a.json", json.dumps({"quaternion_order": "wxyz", "poses": recs_wxyz}))
    b = write(tmp_path / "b.json", json.dumps(recs_xyzw))
    c = write(tmp_path / "c.json", json.dumps(recs_named))
    d = write(tmp_path / "d.json", json.dumps(recs_wxyz))
    for p in (a, b, c):
        np.testing.assert_allclose(io.load_poses(p), T5, atol=1e-12)
    np.testing.assert_allclose(io.load_poses(d, quaternion_order="wxyz"), T5, atol=1e-12)
    with pytest.raises(
        PoseFileError, match=r"d\.json record 1: 'quaternion' is a list, which does not say"
    ):
        io.load_poses(d)
    with pytest.raises(
        PoseFileError,
        match=r"a\.json: the file declares quaternion_order 'wxyz' but quaternion_order='xyzw'",
    ):
        io.load_poses(a, quaternion_order="xyzw")
    with pytest.raises(
        PoseFileError, match=r"b\.json record 1: the record declares quaternion_order 'xyzw'"
    ):
        io.load_poses(b, quaternion_order="wxyz")


def test_rvec_columns_are_opencv_rodrigues(tmp_path):
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(3)
    rvecs = rng.normal(size=(4, 3))
    tvecs = rng.normal(size=(4, 3))
    lines = ["rvec_0,rvec_1,rvec_2,tvec_0,tvec_1,tvec_2"]
    lines += [",".join(repr(float(v)) for v in [*r, *t]) for r, t in zip(rvecs, tvecs, strict=True)]
    T = io.load_poses(write(tmp_path / "pnp.csv", "\n".join(lines)))
    for i in range(4):
        np.testing.assert_allclose(T[i, :3, :3], cv2.Rodrigues(rvecs[i])[0], atol=1e-12)
        np.testing.assert_array_equal(T[i, :3, 3], tvecs[i])


def test_headerless_table_with_columns_and_extra_columns(tmp_path):
    # the layout of tabb_ds1/cali_extrinsics.txt: index, R row-major, t
    lines = ["# index r11 ... r33 t1 t2 t3"]
    for i, M in enumerate(T5):
        lines.append(
            " ".join([str(i), *(num(v) for v in M[:3, :3].ravel()), *(num(v) for v in M[:3, 3])])
        )
    path = write(tmp_path / "extrinsics.txt", "\n".join(lines))
    T = io.load_poses(path, columns=["index", *R11, "t1", "t2", "t3"])
    np.testing.assert_array_equal(T, T5)
    poses, extra = read_pose_table(path, columns=["index", *R11, "t1", "t2", "t3"])
    assert extra == {"index": ["0", "1", "2", "3", "4"]}
    with pytest.raises(
        PoseFileError,
        match=r"extrinsics\.txt line 2: expected 4 numbers per matrix row, or 16 \(4x4\) or 12 "
        r"\(3x4\) numbers per line, got 13; .*columns=",
    ):
        io.load_poses(path)


def test_header_with_ignored_columns_and_column_mapping(tmp_path):
    text = quaternion_table(
        T5, ["pos_x", "pos_y", "pos_z", "rot_w", "rot_x", "rot_y", "rot_z"], "wxyz"
    )
    lines = text.splitlines()
    lines = ["stamp;" + lines[0].replace(",", ";")] + [
        f"{k}.5;" + s.replace(",", ";") for k, s in enumerate(lines[1:])
    ]
    path = write(tmp_path / "log.csv", "\n".join(lines))
    mapping = {
        "x": "pos_x",
        "y": "pos_y",
        "z": "pos_z",
        "qw": "rot_w",
        "qx": "rot_x",
        "qy": "rot_y",
        "qz": "rot_z",
    }
    np.testing.assert_allclose(io.load_poses(path, columns=mapping), T5, atol=1e-12)
    with pytest.raises(PoseFileError, match=r"log\.csv line 1 \(header\): no translation columns"):
        io.load_poses(path)
    with pytest.raises(PoseFileError, match="maps 'x' to 'px', but there is no such column"):
        io.load_poses(path, columns={**mapping, "x": "px"})
    with pytest.raises(ValueError, match="unknown jaxcal column name"):
        io.load_poses(path, columns={"foo": "pos_x"})


def test_txt_with_header_is_a_table(tmp_path):
    text = quaternion_table(T5, ["x", "y", "z", "qw", "qx", "qy", "qz"], "wxyz").replace(",", " ")
    np.testing.assert_allclose(io.load_poses(write(tmp_path / "tum.txt", text)), T5, atol=1e-12)


# ---------------------------------------------------------------------------------------
# Results


def test_result_to_dict_and_save_result_json(tmp_path):
    import equinox as eqx
    import jax.numpy as jnp

    from jaxcal import LinearSolution, PoseResiduals

    X, Z = jnp.asarray(T5[0]), jnp.asarray(T5[1])
    sol = LinearSolution(X=X, Z=Z)
    res = PoseResiduals(
        rotation_deg=jnp.asarray([0.5, 0.25], dtype=jnp.float32),
        translation=jnp.asarray([1.0, np.nan]),
    )
    d = io.save_result(
        tmp_path / "calib.json",
        sol,
        units="mm",
        method="shah",
        status=np.int32(0),
        std={"X_rotation_deg": np.float64(0.01), "X_translation": np.array([0.1, 0.2, 0.3])},
        residuals=res,
        conventions={"A": "T_camera<-board", "B": "T_hand<-base"},
    )
    assert isinstance(res, eqx.Module)
    assert d["X"]["quaternion_wxyz"] == pytest.approx(quat_wxyz(X[:3, :3]).tolist(), abs=1e-12)
    assert d["Z"]["translation"] == Z[:3, 3].tolist()
    text = (tmp_path / "calib.json").read_text()
    assert "NaN" not in text  # standard JSON
    raw = json.loads(text)
    assert raw["equation"] == "A_i X = Z B_i" and raw["quaternion_order"] == "wxyz"
    assert raw["residuals"] == {"rotation_deg": [0.5, 0.25], "translation": [1.0, None]}
    assert raw["status"] == 0 and raw["method"] == "shah" and raw["units"] == "mm"
    back = io.load_result(tmp_path / "calib.json")
    np.testing.assert_array_equal(back["X"], X)
    np.testing.assert_array_equal(back["Z"], Z)
    assert back["std"]["X_translation"] == [0.1, 0.2, 0.3]
    # a result file is also a pose file for one pose
    np.testing.assert_array_equal(io.load_poses(tmp_path / "calib.json", key="Z")[0], Z)


def test_result_object_fields_and_status_enumeration(tmp_path):
    import equinox as eqx
    import optimistix as optx

    class Result(eqx.Module):
        X: np.ndarray
        Z: np.ndarray
        E: float
        status: optx.RESULTS
        method: str = eqx.field(static=True)

    r = Result(T5[0], T5[1], 0.25, optx.RESULTS.max_steps_reached, "refine")
    d = io.save_result(tmp_path / "r.json", r, units="m")
    raw = json.loads((tmp_path / "r.json").read_text())
    assert raw == d
    assert (raw["E"], raw["status"], raw["method"], raw["units"]) == (
        0.25,
        "max_steps_reached",
        "refine",
        "m",
    )
    assert list(raw)[:4] == ["equation", "quaternion_order", "X", "Z"]


def test_status_names_of_every_status_and_of_a_batch(tmp_path):
    """Every jaxcal.RESULTS status has its name (found through the public API), optimistix's
    and lineax's statuses too, and a vmapped batch of statuses is written as names."""
    import jax
    import jax.numpy as jnp
    import lineax as lx
    import optimistix as optx

    from jaxcal import RESULTS
    from jaxcal.calibration._status import STATUS_NAMES
    from jaxcal.io._results import status_names

    assert len(STATUS_NAMES) == len(set(STATUS_NAMES)) == len(RESULTS)
    for name in STATUS_NAMES:
        assert status_names(getattr(RESULTS, name)) == name
    assert status_names(optx.RESULTS.nonlinear_divergence) == "nonlinear_divergence"
    assert status_names(lx.RESULTS.singular) == "singular"

    def pick(flag):
        return RESULTS.where(flag, RESULTS.degenerate, RESULTS.successful)

    batch = jax.vmap(jax.vmap(pick))(jnp.array([[True, False], [False, False]]))
    expected = [["degenerate", "successful"], ["successful", "successful"]]
    assert status_names(batch) == expected
    d = io.save_result(tmp_path / "b.json", (T5[:2], T5[2:4]), status=batch)
    assert d["status"] == expected
    assert json.loads((tmp_path / "b.json").read_text())["status"] == expected


def test_save_result_yaml_and_tuple(tmp_path):
    yaml = pytest.importorskip("yaml")
    d = io.save_result(tmp_path / "calib.yaml", (T5[0], T5[1]), rms=float("nan"), n_poses=5)
    raw = yaml.safe_load((tmp_path / "calib.yaml").read_text())
    assert np.isnan(raw["rms"]) and raw["n_poses"] == 5
    back = io.load_result(tmp_path / "calib.yaml")
    np.testing.assert_array_equal(back["X"], T5[0])
    np.testing.assert_array_equal(back["Z"], T5[1])
    assert d["X"]["matrix"] == T5[0].tolist()
    # a dict with arrays, and one already converted, give the same file content
    d2 = io.save_result(tmp_path / "c2.json", {"X": T5[0], "Z": T5[1], "rms": 1.5})
    d3 = io.save_result(tmp_path / "c3.json", d2, format="json")
    assert d2 == d3


def test_result_errors(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        io.result_to_dict(T5[0], T5[1], X=1)
    with pytest.raises(ValueError, match="X must be a 4x4"):
        io.result_to_dict(np.eye(3), T5[1])
    with pytest.raises(TypeError, match="result must be"):
        io.save_result(tmp_path / "r.json", 42)
    with pytest.raises(ValueError, match="json or yaml"):
        io.save_result(tmp_path / "r.csv", (T5[0], T5[1]))


# ---------------------------------------------------------------------------------------
# Atomic writes and optional YAML


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    with pytest.raises(TypeError, match="cannot write a object"):
        io.save_result(tmp_path / "r.json", (T5[0], T5[1]), bad=object())
    assert list(tmp_path.iterdir()) == []

    old = io.save_poses(tmp_path / "p.txt", T5)
    before = old.read_bytes()
    with pytest.raises(ValueError, match=r"T\[1\] \(pose 1\): rotation block is not orthonormal"):
        bad = T5.copy()
        bad[1, :3, :3] *= 2
        io.save_poses(old, bad)

    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        io.save_poses(old, T5[:2])
    with pytest.raises(OSError, match="disk full"):
        io.save_json(tmp_path / "new.json", {"a": 1})
    assert old.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["p.txt"]


def test_yaml_is_optional(tmp_path, monkeypatch):
    path = write(
        tmp_path / "p.yaml", "- [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n"
    )
    monkeypatch.setitem(sys.modules, "yaml", None)
    with pytest.raises(ImportError, match="optional dependency PyYAML: pip install pyyaml"):
        io.load_poses(path)
    with pytest.raises(ImportError, match="PyYAML"):
        io.save_yaml(tmp_path / "r.yaml", {"a": 1})
    assert [p.name for p in tmp_path.iterdir()] == ["p.yaml"]


# ---------------------------------------------------------------------------------------
# Malformed files: every error names the file and the line / row / record


def block_text(T):
    return "\n\n".join("\n".join(" ".join(num(v) for v in row) for row in M) for M in T) + "\n"


def test_txt_wrong_count_of_numbers(tmp_path):
    lines = block_text(T5[:2]).splitlines()  # lines 6-9 hold the second matrix
    lines[6] = "0.5 0.25 1.0"  # line 7
    with pytest.raises(
        PoseFileError, match=r"poses\.txt line 7: expected 4 numbers per matrix row, got 3"
    ):
        io.load_poses(write(tmp_path / "poses.txt", "\n".join(lines)))
    rows = [" ".join(map(num, M.ravel())) for M in T5[:3]]
    rows[1] += " 1.0"
    with pytest.raises(
        PoseFileError,
        match=r"rows\.txt line 2: expected 16 numbers \(one 4x4 matrix per line, row-major, "
        r"as on line 1\), got 17",
    ):
        io.load_poses(write(tmp_path / "rows.txt", "\n".join(rows)))
    with pytest.raises(
        PoseFileError,
        match=r"short\.txt lines 6-8: incomplete matrix: 3 row\(s\) of 4 numbers, expected 4",
    ):
        io.load_poses(write(tmp_path / "short.txt", "\n".join(block_text(T5[:2]).splitlines()[:8])))
    with pytest.raises(
        PoseFileError, match=r"five\.txt line 1: expected 4 numbers per matrix row, or 16 .* got 5"
    ):
        io.load_poses(write(tmp_path / "five.txt", "1 2 3 4 5\n"))


def test_txt_count_line(tmp_path):
    with pytest.raises(
        PoseFileError, match=r"count\.txt line 1: the count says 3 poses but the file holds 2"
    ):
        io.load_poses(write(tmp_path / "count.txt", "3\n" + block_text(T5[:2])))
    with pytest.raises(
        PoseFileError,
        match=r"frac\.txt line 2: a line holding a single number must be the pose count",
    ):
        io.load_poses(write(tmp_path / "frac.txt", "# comment\n2.5\n" + block_text(T5[:2])))


def test_txt_non_number_nan_and_label(tmp_path):
    lines = block_text(T5[:1]).splitlines()
    lines[2] = lines[2].replace(lines[2].split()[1], "abc", 1)
    with pytest.raises(PoseFileError, match=r"poses\.txt line 3: value 2 is not a number: 'abc'"):
        io.load_poses(write(tmp_path / "poses.txt", "\n".join(lines)))
    lines[2] = "nan 0 0 1"
    with pytest.raises(PoseFileError, match=r"nan\.txt line 3: value 1 is not finite: 'nan'"):
        io.load_poses(write(tmp_path / "nan.txt", "\n".join(lines)))
    with pytest.raises(PoseFileError, match=r"label\.txt line 1: expected numbers .*got 'X'"):
        io.load_poses(write(tmp_path / "label.txt", "X\n" + block_text(T5[:1])))


def test_txt_not_rigid(tmp_path):
    bad = T5[:3].copy()
    bad[1, 0, :3] *= 1.01  # a scaled row: not orthonormal
    with pytest.raises(
        PoseFileError, match=r"poses\.txt lines 6-9 \(pose 1\): rotation block is not orthonormal"
    ):
        io.load_poses(write(tmp_path / "poses.txt", block_text(bad)))
    bad = T5[:2].copy()
    bad[1, 3] = [0, 0, 1, 1]
    with pytest.raises(
        PoseFileError, match=r"row\.txt line 2 \(pose 1\): last row must be \[0, 0, 0, 1\]"
    ):
        io.load_poses(
            write(tmp_path / "row.txt", "\n".join(" ".join(map(num, M.ravel())) for M in bad))
        )
    bad = T5[:1].copy()
    bad[0, :3, 0] *= -1  # a reflection
    with pytest.raises(
        PoseFileError, match=r"refl\.txt lines 1-4 \(pose 0\): rotation block has determinant -1"
    ):
        io.load_poses(write(tmp_path / "refl.txt", block_text(bad)))


def test_empty_files(tmp_path):
    for name in ("e.txt", "e.csv", "e.json", "e.yaml"):
        with pytest.raises(PoseFileError, match=rf"{name}: no poses found"):
            io.load_poses(write(tmp_path / name, ""))
    with pytest.raises(PoseFileError, match=r"c\.txt: no poses found"):
        io.load_poses(write(tmp_path / "c.txt", "# nothing but comments\n\n"))
    with pytest.raises(PoseFileError, match=r"h\.csv: no poses found"):
        io.load_poses(write(tmp_path / "h.csv", "x,y,z,qw,qx,qy,qz\n"))
    with pytest.raises(PoseFileError, match=r"l\.json: no poses found"):
        io.load_poses(write(tmp_path / "l.json", "[]"))
    np.save(tmp_path / "e.npy", np.zeros((0, 4, 4)))
    with pytest.raises(PoseFileError, match=r"e\.npy: no poses found"):
        io.load_poses(tmp_path / "e.npy")


def csv_text():
    return quaternion_table(T5[:4], ["x", "y", "z", "qw", "qx", "qy", "qz"], "wxyz")


def test_csv_non_number_and_nan(tmp_path):
    lines = csv_text().splitlines()
    v = lines[3].split(",")
    v[3] = "abc"
    lines[3] = ",".join(v)
    with pytest.raises(
        PoseFileError, match=r"poses\.csv row 3 \(line 4\): column 'qw' is not a number: 'abc'"
    ):
        io.load_poses(write(tmp_path / "poses.csv", "\n".join(lines)))
    v[3], v[0] = "1", "NaN"
    lines[3] = ",".join(v)
    with pytest.raises(
        PoseFileError, match=r"nan\.csv row 3 \(line 4\): column 'x' is not finite: 'NaN'"
    ):
        io.load_poses(write(tmp_path / "nan.csv", "\n".join(lines)))


def test_csv_wrong_count_missing_columns_and_header(tmp_path):
    lines = csv_text().splitlines()
    short = lines[:2] + [lines[2].rsplit(",", 1)[0]] + lines[3:]
    with pytest.raises(
        PoseFileError,
        match=r"short\.csv row 2 \(line 3\): expected 7 columns as in the header, got 6",
    ):
        io.load_poses(write(tmp_path / "short.csv", "\n".join(short)))
    no_z = "\n".join(",".join(s.split(",")[:2] + s.split(",")[3:]) for s in lines)
    with pytest.raises(
        PoseFileError,
        match=r"noz\.csv line 1 \(header\): missing translation column\(s\) 'z' \(found 'x', 'y'\)",
    ):
        io.load_poses(write(tmp_path / "noz.csv", no_z))
    no_qy = "\n".join(",".join(s.split(",")[:5] + s.split(",")[6:]) for s in lines)
    with pytest.raises(
        PoseFileError, match=r"noqy\.csv line 1 \(header\): missing quaternion column\(s\) 'qy'"
    ):
        io.load_poses(write(tmp_path / "noqy.csv", no_qy))
    no_rot = "\n".join(",".join(s.split(",")[:3]) for s in lines)
    with pytest.raises(PoseFileError, match=r"norot\.csv line 1 \(header\): no rotation columns"):
        io.load_poses(write(tmp_path / "norot.csv", no_rot))
    with pytest.raises(
        PoseFileError, match=r"nohead\.csv line 1 \(header\): expected a header row"
    ):
        io.load_poses(write(tmp_path / "nohead.csv", "\n".join(lines[1:])))
    dup = "x,y,z,X,qw,qx,qy,qz\n1,2,3,4,1,0,0,0\n"
    with pytest.raises(PoseFileError, match=r"dup\.csv line 1 \(header\): duplicate column 'X'"):
        io.load_poses(write(tmp_path / "dup.csv", dup))
    both = "x,y,z,qw,qx,qy,qz,rx,ry,rz\n1,2,3,1,0,0,0,0,0,0\n"
    with pytest.raises(PoseFileError, match=r"both\.csv line 1 \(header\): ambiguous rotation"):
        io.load_poses(write(tmp_path / "both.csv", both))


def test_bad_quaternion_norm(tmp_path):
    lines = csv_text().splitlines()
    v = lines[2].split(",")
    v[3:] = [repr(2 * float(c)) for c in v[3:]]
    lines[2] = ",".join(v)
    with pytest.raises(
        PoseFileError, match=r"poses\.csv row 2 \(line 3\): quaternion norm 2 is not 1"
    ):
        io.load_poses(write(tmp_path / "poses.csv", "\n".join(lines)))
    recs = [
        {"t": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]},
        {"t": [0, 0, 0], "quaternion_wxyz": [0.9, 0, 0, 0]},
    ]
    with pytest.raises(PoseFileError, match=r"q\.json record 2: quaternion norm 0\.9 is not 1"):
        io.load_poses(write(tmp_path / "q.json", json.dumps(recs)))


def test_json_malformed(tmp_path):
    good = T5[0].tolist()
    with pytest.raises(
        PoseFileError,
        match=r"poses\.json record 2: expected a 4x4 or 3x4 matrix \(nested list of rows\), "
        r"got 4 rows of \[3, 4\] numbers",
    ):
        io.load_poses(
            write(tmp_path / "poses.json", json.dumps([good, [r[:3] for r in good[:1]] + good[1:]]))
        )
    with pytest.raises(
        PoseFileError, match=r"str\.json record 1: matrix\[1\]\[2\] is not a number: 'a'"
    ):
        bad = [list(r) for r in good]
        bad[1][2] = "a"
        io.load_poses(write(tmp_path / "str.json", json.dumps([bad])))
    with pytest.raises(
        PoseFileError, match=r"nan\.json record 1: 'matrix'\[0\]\[3\] is not finite: nan"
    ):
        bad = [list(r) for r in good]
        bad[0][3] = float("nan")
        io.load_poses(write(tmp_path / "nan.json", json.dumps([{"matrix": bad}])))
    with pytest.raises(
        PoseFileError, match=r"rigid\.json record 2 \(pose 1\): rotation block is not orthonormal"
    ):
        bad = np.array(good)
        bad[:3, :3] *= 1.1
        io.load_poses(
            write(tmp_path / "rigid.json", json.dumps({"poses": [good, {"matrix": bad.tolist()}]}))
        )
    with pytest.raises(PoseFileError, match=r"syntax\.json line 3: invalid JSON"):
        io.load_poses(write(tmp_path / "syntax.json", "[\n [1, 2],\n [3 4]\n]"))
    with pytest.raises(
        PoseFileError,
        match=r"keys\.json record 1: expected a 4x4 matrix, an object with 'matrix', or "
        r"'translation' with a rotation .*got entries \['pos', 'rot'\]",
    ):
        io.load_poses(
            write(tmp_path / "keys.json", json.dumps([{"pos": [0, 0, 0], "rot": [1, 0, 0, 0]}]))
        )
    with pytest.raises(
        PoseFileError, match=r"t\.json record 1: 'translation' must be a list of 3 numbers"
    ):
        io.load_poses(
            write(tmp_path / "t.json", json.dumps([{"translation": [0, 0], "rvec": [0, 0, 0]}]))
        )
    with pytest.raises(
        PoseFileError,
        match=r"top\.json: expected a list of poses or a mapping with a 'poses' entry, got int",
    ):
        io.load_poses(write(tmp_path / "top.json", "3"))
    with pytest.raises(
        PoseFileError,
        match=r"map\.json: expected a list of poses or a mapping with a 'poses' entry; "
        r"got entries \['X'\]",
    ):
        io.load_poses(write(tmp_path / "map.json", json.dumps({"X": good})))
    with pytest.raises(PoseFileError, match=r"u\.json: entry 'units' must be one of"):
        io.load_poses(write(tmp_path / "u.json", json.dumps({"units": "furlong", "poses": [good]})))


def test_yaml_malformed_and_never_executes(tmp_path):
    pytest.importorskip("yaml")
    with pytest.raises(
        PoseFileError, match=r"bad\.yaml line 3: invalid YAML: expected <block end>"
    ):
        io.load_poses(write(tmp_path / "bad.yaml", "poses:\n  - [1, 2]\n - x\n"))
    with pytest.raises(PoseFileError, match=r"code\.yaml line 1: invalid YAML"):
        io.load_poses(write(tmp_path / "code.yaml", "!!python/object/apply:os.getcwd []\n"))
    # YAML 1.1 reads 1e-5 (no dot) as a string: accepted as a number
    text = "poses:\n- translation: [1e-5, 0, 0]\n  quaternion_wxyz: [1, 0, 0, 0]\n"
    T = io.load_poses(write(tmp_path / "e.yaml", text))
    assert T[0, 0, 3] == 1e-5
    with pytest.raises(
        PoseFileError, match=r"s\.yaml record 1: 'translation'\[0\] is not a number: 'one'"
    ):
        io.load_poses(write(tmp_path / "s.yaml", text.replace("1e-5", "one")))


def test_npy_malformed(tmp_path):
    np.save(tmp_path / "shape.npy", np.zeros((3, 4, 3)))
    with pytest.raises(
        PoseFileError,
        match=r"shape\.npy: array: expected an array of shape \(n, 4, 4\) \(or \(n, 3, 4\)\), "
        r"got shape \(3, 4, 3\)",
    ):
        io.load_poses(tmp_path / "shape.npy")
    obj = np.empty(2, dtype=object)
    obj[0], obj[1] = T5[0], T5[1]
    np.save(tmp_path / "obj.npy", obj, allow_pickle=True)
    with pytest.raises(
        PoseFileError,
        match=r"obj\.npy: it holds Python objects \(an object array\).*never unpickles files",
    ):
        io.load_poses(tmp_path / "obj.npy")
    (tmp_path / "pickle.npy").write_bytes(pickle.dumps(T5))
    with pytest.raises(PoseFileError, match=r"pickle\.npy: holds pickled Python data"):
        io.load_poses(tmp_path / "pickle.npy")
    np.savez(tmp_path / "obj.npz", poses=obj, allow_pickle=True)
    with pytest.raises(
        PoseFileError, match=r"obj\.npz: array 'poses': it holds Python objects .*never unpickles"
    ):
        io.load_poses(tmp_path / "obj.npz", key="poses")
    np.save(tmp_path / "str.npy", np.array([["a"] * 4] * 4))
    with pytest.raises(PoseFileError, match=r"str\.npy: array: expected a numeric array"):
        io.load_poses(tmp_path / "str.npy")
    bad = T5.copy()
    bad[2, 1, 1] = np.inf
    np.save(tmp_path / "inf.npy", bad)
    with pytest.raises(PoseFileError, match=r"inf\.npy pose 2: contains non-finite values"):
        io.load_poses(tmp_path / "inf.npy")
    bad = T5.copy()
    bad[3, :3, :3] = bad[3, :3, :3].T.copy() * 1.5
    np.save(tmp_path / "scaled.npy", bad)
    with pytest.raises(
        PoseFileError, match=r"scaled\.npy pose 3: rotation block is not orthonormal"
    ):
        io.load_poses(tmp_path / "scaled.npy")
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(PoseFileError, match=r"junk\.npy: truncated or corrupted \.npy file"):
        io.load_poses(tmp_path / "junk.npy")


def _damaged_numpy_files(folder):
    """``{name: expected message}`` of truncated, corrupted and foreign .npy/.npz files."""
    np.save(folder / "good.npy", T5)
    np.savez(folder / "good.npz", poses=T5)
    npy, npz = (folder / "good.npy").read_bytes(), (folder / "good.npz").read_bytes()
    corrupt = bytearray(npz)
    member = npz.index(b"\x93NUMPY")  # inside the archive's (stored) member
    corrupt[member + 200] ^= 0xFF  # a changed byte of the array: the CRC no longer matches
    noise = bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8))
    files = {
        "short.npz": (npz[: len(npz) // 2], r"truncated or corrupted \.npz archive"),
        "crc.npz": (bytes(corrupt), r"truncated or corrupted \.npz archive \(array 'poses'\)"),
        "short.npy": (npy[:-40], r"truncated or corrupted \.npy file"),
        "header.npy": (npy[:20], r"truncated or corrupted \.npy file"),
        "noise.npy": (b"\x01" + noise, r"not a NumPy \.npy or \.npz file"),
        "noise.npz": (b"\x01" + noise, r"not a NumPy \.npy or \.npz file"),
        "empty.npy": (b"", r"the file is empty"),
    }
    for name, (payload, _) in files.items():
        (folder / name).write_bytes(payload)
    return {name: message for name, (_, message) in files.items()}


def test_damaged_numpy_files_give_one_line_errors(tmp_path):
    """Truncated or corrupted .npz/.npy files and random bytes: a PoseFileError naming the
    file and the problem, never zipfile's BadZipFile or NumPy's allow_pickle advice."""
    for name, message in _damaged_numpy_files(tmp_path).items():
        with pytest.raises(PoseFileError) as info:
            io.load_poses(tmp_path / name)
        text = str(info.value)
        assert text.startswith(str(tmp_path / name) + ": "), text
        assert "\n" not in text and "allow_pickle" not in text, text
        assert not isinstance(info.value, zipfile.BadZipFile)
        assert info.match(message), (name, text)


def test_binary_file_as_text_and_missing_file(tmp_path):
    (tmp_path / "bin.txt").write_bytes(b"1 0 0 0\n\xff\xfe\x00")
    with pytest.raises(PoseFileError, match=r"bin\.txt line 2: not a UTF-8 text file"):
        io.load_poses(tmp_path / "bin.txt")
    with pytest.raises(FileNotFoundError):
        io.load_poses(tmp_path / "missing.txt")


def test_pose_file_error_is_a_value_error_and_pickles():
    e = PoseFileError("poses.txt", "expected 4 numbers per matrix row, got 3", "line 7")
    assert isinstance(e, ValueError)
    assert str(e) == "poses.txt line 7: expected 4 numbers per matrix row, got 3"
    e2 = pickle.loads(pickle.dumps(e))
    assert (e2.path, e2.where, e2.reason, str(e2)) == (e.path, e.where, e.reason, str(e))


def test_save_poses_refuses_bad_input(tmp_path):
    with pytest.raises(ValueError, match=r"shape \(n, 4, 4\)"):
        io.save_poses(tmp_path / "p.npy", np.zeros((2, 3, 3)))
    bad = T5.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"T\[0\] \(pose 0\) contains non-finite"):
        io.save_poses(tmp_path / "p.csv", bad)
    with pytest.raises(ValueError, match="stores whole matrices"):
        io.save_poses(tmp_path / "p.txt", T5, rotation="quaternion")
    assert list(tmp_path.iterdir()) == []
