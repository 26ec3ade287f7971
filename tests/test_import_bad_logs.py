"""Catalogue: robot logs broken the ways they break in the wild, and what the importers do (issue 17).

Each case is one error naming the file and line (exit 2 through the CLI), or a documented repair with a
warning; never a traceback or a silent wrong answer.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import yaml

from tipseg.data.importers import read_joint_log
from tipseg.data.importers.cartesian import read_jigsaws
from tipseg.errors import TipsegError

HEAD = "timestamp_s,yaw,pitch,insertion,roll,wrist_pitch,wrist_yaw,jaw"
ROWS = ["0.0,0.01,0.02,0.12,0.1,0.2,-0.1,0.3", "0.1,0.02,0.02,0.121,0.1,0.2,-0.1,0.31",
        "0.2,0.03,0.02,0.122,0.1,0.2,-0.1,0.32"]


def _plain(tmp_path, rows, head=HEAD):
    path = tmp_path / "psm1.csv"
    path.write_text("\n".join([head, *rows]) + "\n")
    return path


DVRK_ERRORS = {
    "truncated row": ([*ROWS[:2], "0.2,0.03,0.02,0.1"], r"psm1\.csv:4: 4 fields but the header has 8"),
    "header only": ([], r"needs a header and at least one row"),
    "NaN joint": ([ROWS[0], "0.1,0.02,nan,0.121,0.1,0.2,-0.1,0.31", ROWS[2]], r"psm1\.csv:3: joint 2 is nan"),
    "inf timestamp": ([ROWS[0], "inf,0.02,0.02,0.121,0.1,0.2,-0.1,0.31"], r"psm1\.csv:3: the timestamp is inf"),
    "NaN jaw": ([ROWS[0], "0.1,0.02,0.02,0.121,0.1,0.2,-0.1,nan"], r"psm1\.csv:3: the jaw is nan"),
    "extra column": ([ROWS[0], ROWS[1] + ",7"], r"psm1\.csv:3: 9 fields but the header has 8"),
    "text in a number": ([ROWS[0], "0.1,0.02,abc,0.121,0.1,0.2,-0.1,0.3"], r"psm1\.csv:3: not a number"),
    "same timestamp, other values": ([ROWS[0], ROWS[1], ROWS[1].replace("0.121", "0.15")],
                                     r"timestamp 0\.1 repeats with other joint values \(lines 3 and 4"),
    "millimetres": ([r.replace("0.12", "120") for r in ROWS], r"millimetres"),
    "degrees": ([r.replace("0.2,-0.1", "20,-10") for r in ROWS], r"degrees"),
}


@pytest.mark.parametrize("case", DVRK_ERRORS)
def test_a_broken_dvrk_joint_log_is_one_error_naming_the_line(tmp_path, case):
    rows, needle = DVRK_ERRORS[case]
    with pytest.raises(TipsegError, match=needle) as err:
        read_joint_log(_plain(tmp_path, rows))
    assert "\n" not in str(err.value) and "psm1.csv" in str(err.value)


def test_a_missing_column_names_the_accepted_layouts(tmp_path):
    with pytest.raises(TipsegError, match="unknown joint-log layout.*accepted: rostopic echo -p"):
        read_joint_log(_plain(tmp_path, [r.rsplit(",", 2)[0] for r in ROWS], head=HEAD.rsplit(",", 2)[0]))
    path = tmp_path / "js.csv"
    path.write_text("%time,field.header.stamp,field.position0\n1,1,0.1\n")
    with pytest.raises(TipsegError, match=r"expected field\.position0\.\.5"):
        read_joint_log(path)


@pytest.mark.parametrize("data", [b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", b"timestamp_s,yaw\x00\n"])
def test_a_binary_joint_log_is_one_error(tmp_path, data):
    path = tmp_path / "psm1.csv"
    path.write_bytes(data)
    with pytest.raises(TipsegError, match="psm1.csv"):
        read_joint_log(path)


def test_unsorted_and_repeated_rows_are_repaired_with_a_warning(tmp_path):
    said = []
    log = read_joint_log(_plain(tmp_path, [ROWS[1], ROWS[0], ROWS[2], ROWS[2]]), warn=said.append)
    assert log.timestamps.tolist() == [0.0, 0.1, 0.2]  # sorted, the repeated last row dropped
    np.testing.assert_allclose(log.joints[:, 2], [0.12, 0.121, 0.122])
    assert log.jaw.tolist() == [0.3, 0.31, 0.32]  # the jaw column moved with its rows
    assert len(said) == 2 and "go back in time (first at line 3): sorted" in said[0] and "dropped" in said[1]
    with pytest.warns(UserWarning, match="sorted by timestamp"):  # the default: Python's warnings
        read_joint_log(_plain(tmp_path, [ROWS[1], ROWS[0]]))


def test_a_utf8_bom_before_the_header_is_read(tmp_path):
    path = tmp_path / "psm1.csv"
    path.write_bytes(b"\xef\xbb\xbf" + "\n".join([HEAD, *ROWS]).encode() + b"\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_joint_log(path).joints.shape == (3, 6)


# --- JIGSAWS (76 numbers per row, no header and no timestamps: row k is at start + k / rate_hz) -----------

def _jigsaws(tmp_path, rows: list[list[float]] | None = None, text: str | None = None):
    rows = _rows() if rows is None else rows
    path = tmp_path / "kt.txt"
    path.write_text(text if text is not None else "\n".join(" ".join(repr(float(v)) for v in r) for r in rows) + "\n")
    return path


def _rows():
    R = np.eye(3).reshape(-1).tolist()
    return [[0.0] * 38 + [0.01 * k, 0.0, 0.1, *R, 0, 0, 0, 0, 0, 0, 0.3] + [0.0] * 19 for k in range(3)]


def _nan(rows, row, col):
    rows[row][col] = float("nan")
    return rows


JIGSAWS_ERRORS = {
    "truncated last row": (lambda p: _jigsaws(p, text=_jigsaws(p).read_text()[:-200]), r"kt\.txt:3: \d+ numbers; a JIGSAWS"),
    "75 numbers (a missing column)": (lambda p: _jigsaws(p, [r[:75] for r in _rows()]), r"kt\.txt:1: 75 numbers"),
    "77 numbers": (lambda p: _jigsaws(p, [[*r, 1.0] for r in _rows()]), r"kt\.txt:1: 77 numbers"),
    "NaN position": (lambda p: _jigsaws(p, _nan(_rows(), 1, 39)), r"kt\.txt:2: block slave_left: column 40 is nan"),
    "NaN gripper": (lambda p: _jigsaws(p, _nan(_rows(), 2, 56)), r"kt\.txt:3: block slave_left: column 57 is nan"),
    "empty file": (lambda p: _jigsaws(p, text=""), r"kt\.txt: no rows"),
    "text": (lambda p: _jigsaws(p, text="a " * 76 + "\n"), r"kt\.txt:1: not a number"),
    "binary": (lambda p: (p / "kt.txt").write_bytes(b"\xff\xfe\x00\x89" * 40) and p / "kt.txt", r"not a text file"),
    "not a rotation (wrong block offset)": (lambda p: _jigsaws(p, [r[1:] + [0.0] for r in _rows()]),
                                            r"kt\.txt:1: block slave_left: the 9 rotation numbers are not a rotation"),
}


@pytest.mark.parametrize("case", JIGSAWS_ERRORS)
def test_a_broken_jigsaws_log_is_one_error_naming_the_line(tmp_path, case):
    make, needle = JIGSAWS_ERRORS[case]
    path = make(tmp_path)
    with pytest.raises(TipsegError, match=needle) as err:
        read_jigsaws(path, "slave_left")
    assert "\n" not in str(err.value)


def test_a_nan_in_another_block_does_not_stop_this_one(tmp_path):
    pos, _, grip = read_jigsaws(_jigsaws(tmp_path, _nan(_rows(), 1, 5)), "slave_left")  # master left's column 6
    assert np.isfinite(pos).all() and grip.tolist() == [0.3, 0.3, 0.3]


@pytest.mark.parametrize("rate", [0, -30, "fast"])
def test_a_jigsaws_rate_that_gives_no_clock_is_refused(tmp_path, tipseg_main, rate):
    from test_import_jigsaws import jigsaws_rows, write_session

    write_session(tmp_path, jigsaws_rows(__import__("test_import_jigsaws").RCM, n=2))
    doc = yaml.safe_load((tmp_path / "session.yaml").read_text())
    doc["arms"]["psm1"]["rate_hz"] = rate
    (tmp_path / "session.yaml").write_text(yaml.safe_dump(doc))
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert code == 2 and len(lines) == 1 and re.search(r"rate_hz", lines[0]), err


@pytest.mark.parametrize("arms", [["psm1"], {"psm1": "joints.csv"}, {"psm1": {"instrument": "large_needle_driver"}},
                                  {"psm1": {"joints": "a.csv", "cartesian": "b.txt"}}])
def test_a_session_with_malformed_arms_is_one_line(tmp_path, tipseg_main, arms):
    (tmp_path / "session.yaml").write_text(yaml.safe_dump({"procedure": "p", "images": "left", "camera": "c.yaml",
                                                           "arms": arms}))
    code, _, err = tipseg_main("import", "dvrk", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert code == 2 and len(lines) == 1 and "arms" in lines[0] and "internal error" not in lines[0], err
