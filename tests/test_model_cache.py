"""Cheaper replay models: the cached and spec-built kinematic models give the features the
former ElementTree route gave (to 1e-9), on the Door data and on the RoboCasa-layout fixture."""

from __future__ import annotations

import gzip
import os
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from demoforge.extractors.episode_features import EpisodeFeatures, episode_features
from demoforge.extractors.scene import (
    ModelCache,
    kinematic_text,
    kinematic_xml,
    load_model,
    load_model_reference,
    read_model_xml,
)
from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.sources.handles import recorded_eef
from tests.robocasa_layout import write_robocasa_dataset

ARRAYS = ("handle", "openness_all", "eef_pos", "hinge_anchor", "hinge_axis")


@pytest.fixture(scope="module")
def robocasa(tmp_path_factory) -> Path:
    return write_robocasa_dataset(tmp_path_factory.mktemp("robocasa_cache") / "OpenCabinet")


def features_of(root: Path, load) -> list[EpisodeFeatures]:
    """Every episode's handle features, computed as the handle source computes them."""
    view = open_dataset(root)
    out = []
    for episode, frames in sorted(view.episodes_frames([e.index for e in view.episodes]).items()):
        extras = view.extras(episode)
        out.append(
            episode_features(
                episode,
                extras.model_path,
                extras.saved_states,
                fixture=(extras.ep_meta.get("fixture_refs") or {}).get("fxtr"),
                recorded_eef=recorded_eef(view, frames),
                num_frames=extras.num_frames,
                load=load,
            )
        )
    return out


def assert_same_features(a: list[EpisodeFeatures], b: list[EpisodeFeatures]) -> None:
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        for name in ARRAYS:
            np.testing.assert_allclose(
                getattr(x, name), getattr(y, name), rtol=0, atol=1e-9, err_msg=name
            )
        assert (x.target_door, x.handle_name, x.door_names) == (
            y.target_door,
            y.handle_name,
            y.door_names,
        )
        assert (x.state_alignment, x.grasp_frame, x.handle_kind) == (
            y.state_alignment,
            y.grasp_frame,
            y.handle_kind,
        )
        if x.eef_error is not None:
            assert abs(x.eef_error - y.eef_error) <= 1e-9


@pytest.mark.parametrize("dataset", ["door_dataset", "robocasa"])
def test_spec_and_cached_models_replay_as_the_reference(dataset, request):
    root = request.getfixturevalue(dataset)
    reference = features_of(root, load_model_reference)
    assert_same_features(reference, features_of(root, partial(load_model, cache=None)))
    cache = ModelCache(size=4)
    cached = partial(load_model, cache=cache)
    assert_same_features(reference, features_of(root, cached))
    assert_same_features(reference, features_of(root, cached))  # every model from the cache
    assert cache.hits >= len(reference) and cache.misses <= len(reference)


def test_cache_compiles_a_shared_model_once_and_stays_bounded(door_dataset, tmp_path):
    path = open_dataset(door_dataset).extras(0).model_path
    cache = ModelCache(size=2)
    first = load_model(path, cache=cache)
    assert load_model(path, cache=cache) is first and (cache.hits, cache.misses) == (1, 1)
    xml = read_model_xml(path)
    paths = []
    for i in range(3):  # one geom size perturbed per copy: three distinct models
        paths.append(tmp_path / f"model-{i}.xml.gz")
        with gzip.open(paths[-1], "wt") as f:
            f.write(_perturb_first_size(xml, 1e-3 * (i + 1)))
    models = [load_model(p, cache=cache) for p in paths]
    assert cache.misses == 4 and len(cache.models) == 2
    assert all(m is not first for m in models)
    assert load_model(paths[0], cache=cache) is not models[0]  # evicted, compiled again
    assert load_model(paths[2], cache=cache) is models[2]


def _perturb_first_size(xml: str, delta: float) -> str:
    """``xml`` with the first number of its first ``size="..."`` attribute grown by ``delta``."""
    at = xml.index('size="') + len('size="')
    end = xml.index('"', at)
    values = xml[at:end].split()
    values[0] = repr(float(values[0]) + delta)
    return xml[:at] + " ".join(values) + xml[end:]


def test_kinematic_text_drops_what_the_tree_route_drops(door_dataset):
    xml = read_model_xml(open_dataset(door_dataset).extras(0).model_path)
    text, tree = kinematic_text(xml), kinematic_xml(xml)
    for tag in ("<texture", "<mesh ", "<geom "):
        assert text.count(tag) == tree.count(tag), tag
    assert xml.count("<texture") > 0 and xml.count("<mesh ") > text.count("<mesh ")


def test_kinematic_text_keeps_an_unnamed_mesh_a_handle_geom_uses():
    xml = (
        '<mujoco><asset><mesh file="/x/handle_bar.stl"/><mesh file="/x/panel.stl"/>'
        '<texture name="t" file="/x/wood.png"/><material name="wood" texture="t"/></asset>'
        '<worldbody><body><geom name="door_handle" type="mesh" mesh="handle_bar" '
        'material="wood"/><geom name="panel" mesh="panel"/></body></worldbody></mujoco>'
    )
    text = kinematic_text(xml)
    assert "handle_bar.stl" in text and "panel.stl" not in text and "<texture" not in text
    assert "material" not in text  # neither the material nor what names it
    assert 'name="door_handle"' in text and 'name="panel"' not in text


def test_kinematic_text_cuts_material_attributes_not_names_that_end_in_material():
    text = kinematic_text(
        '<mujoco><worldbody><geom name="a"\tmaterial="m" size="1"/>'
        '<site name="s" submaterial="k"/></worldbody></mujoco>'
    )
    assert 'material="m"' not in text and 'submaterial="k"' in text and 'size="1"' in text


def test_doors_are_found_once_per_model_object_and_per_override(door_dataset):
    from demoforge.extractors.doors import discover_doors, find_eef
    from demoforge.extractors.episode_features import Overrides, model_structure

    path = open_dataset(door_dataset).extras(0).model_path
    model = load_model(path, cache=ModelCache(size=2))
    doors, eef, fingers = model_structure(model, Overrides())
    again = model_structure(model, Overrides())
    assert again[0] == doors and again[0] is not doors  # a copy of the cached list
    assert doors == discover_doors(model) and eef == find_eef(model) and fingers
    joint = doors[0].joint_name
    overridden = model_structure(model, Overrides(door_joint=joint, handle_point="body"))
    assert overridden[0] == discover_doors(model, joint, None, "body")
    other = load_model(path, cache=None)  # the same XML, another model object
    assert model_structure(other, Overrides())[0] == doors


def test_copies_of_a_model_file_share_one_model_and_a_broken_copy_is_named(door_dataset, tmp_path):
    import shutil

    from demoforge.extractors.scene import SceneError

    path = open_dataset(door_dataset).extras(0).model_path
    cache = ModelCache(size=4)
    first = load_model(path, cache=cache)
    copy = shutil.copyfile(path, tmp_path / "copy.xml.gz")  # the same bytes
    regzipped = tmp_path / "regzipped.xml.gz"  # the same text, another gzip header
    with gzip.GzipFile(regzipped, "wb", mtime=12345) as f:
        f.write(read_model_xml(path).encode())
    assert regzipped.read_bytes() != path.read_bytes()
    assert load_model(copy, cache=cache) is first
    assert load_model(regzipped, cache=cache) is first
    assert cache.misses == 1 and len(cache.texts) == 2
    broken = tmp_path / "broken.xml.gz"
    broken.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(SceneError, match="broken.xml.gz: cannot read model XML"):
        load_model(broken, cache=cache)


def test_reused_replay_data_traces_what_a_fresh_one_does(door_dataset):
    import mujoco

    from demoforge.extractors.episode_features import Overrides, model_structure
    from demoforge.extractors.replay import replay_data, trace_kinematics

    view = open_dataset(door_dataset)
    model = load_model(view.extras(0).model_path, cache=None)
    doors, eef, fingers = model_structure(model, Overrides())
    assert replay_data(model) is replay_data(model)
    for episode in (1, 0):  # episode 0 starts where episode 1's last frame left the data
        states = view.extras(episode).saved_states
        shared = trace_kinematics(model, states, doors, eef, fingers, replay_data(model))
        fresh = trace_kinematics(model, states, doors, eef, fingers, mujoco.MjData(model))
        for name, values in vars(fresh).items():
            np.testing.assert_array_equal(getattr(shared, name), values, err_msg=name)


def test_a_process_holding_many_replay_datas_can_still_fork(door_dataset):
    """The replay cache keeps an ``MjData`` per model (32). At the arena robosuite's model asks
    for (njmax = nconmax = 5000: 1.3 GB of address space each), enough of them to exceed RAM made
    the kernel refuse a plain ``fork`` (CI's Chromium launch failed with ENOMEM). The kinematic
    model's arena is small, and a forking child starts with that many held."""
    import subprocess

    import mujoco

    path = open_dataset(door_dataset).extras(0).model_path
    full, kinematic = load_model(path, kinematic=False, cache=None), load_model(path, cache=None)
    ram = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    held = [mujoco.MjData(kinematic) for _ in range(max(32, ram // full.narena + 2))]
    assert kinematic.narena * len(held) < ram / 4 < full.narena * len(held)
    done = subprocess.run(["true"], preexec_fn=lambda: None, check=False)  # fork, not vfork
    assert done.returncode == 0 and len(held) >= 32
