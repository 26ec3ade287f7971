"""Procedure profiles: the five built-ins load and differ; a bad field is one readable error."""

from __future__ import annotations

import pytest
import yaml

from tipseg.errors import TipsegError
from tipseg.synth.profiles import BUILTIN_PROFILES, load_profile, load_profiles


def _builtin_dict(name="porcine_distal_gastrectomy") -> dict:
    return load_profile(name).model_dump(mode="json")


def test_builtins_load_and_are_the_papers_five():
    profiles = load_profiles(BUILTIN_PROFILES)
    assert [p.name for p in profiles] == list(BUILTIN_PROFILES) == [
        "porcine_distal_gastrectomy", "cadaver_distal_gastrectomy", "cadaver_fundoplication",
        "cadaver_prostatectomy", "cadaver_tme"]


def test_builtins_differ_in_look_not_only_in_name():
    tissue = {p.name: p.tissue for p in load_profiles(BUILTIN_PROFILES)}
    colours = {tuple(t.base_rgb) for t in tissue.values()}
    fat = sorted(t.fat_fraction for t in tissue.values())
    assert len(colours) == 5
    assert fat[-1] - fat[0] > 0.3  # TME is fatty, the porcine one lean


def _write(tmp_path, data, name="mine.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_user_profile_loads(tmp_path):
    d = _builtin_dict() | {"name": "my_procedure"}
    assert load_profile(_write(tmp_path, d)).name == "my_procedure"


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["tissue"].pop("gloss"), "tissue.gloss"),
    (lambda d: d["tissue"].__setitem__("gloss", 7.0), "tissue.gloss"),
    (lambda d: d["lighting"].__setitem__("jpeg_quality", 101), "lighting.jpeg_quality"),
    (lambda d: d["tissue"].__setitem__("base_rgb", [1.2, 0.4, 0.4]), "tissue.base_rgb"),
    (lambda d: d["scene"].__setitem__("working_distance_mm", {"low": 90, "high": 60}), "scene.working_distance_mm"),
    (lambda d: d["artefacts"].__setitem__("smoek", 0.1), "artefacts.smoek"),
    (lambda d: d["scene"].__setitem__("instrument_mix", {}), "scene.instrument_mix"),
])
def test_bad_field_is_one_line_naming_it(tmp_path, mutate, field):
    d = _builtin_dict()
    mutate(d)
    path = _write(tmp_path, d)
    with pytest.raises(TipsegError) as err:
        load_profile(path)
    msg = str(err.value)
    assert field in msg and str(path) in msg and "\n" not in msg


def test_not_yaml_and_unknown_name(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tissue: [unclosed")
    with pytest.raises(TipsegError, match="not valid YAML"):
        load_profile(bad)
    with pytest.raises(TipsegError, match="unknown procedure profile"):
        load_profile("no_such_procedure")
    with pytest.raises(TipsegError, match="share a name"):
        load_profiles(["cadaver_tme", "cadaver_tme"])
