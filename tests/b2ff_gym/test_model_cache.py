"""``b2ff_gym.model_cache``: a model loaded from the cache is the compiled model, bit for bit."""

from __future__ import annotations

import os

import mujoco
import numpy as np
import pytest

from b2ff_gym import _libero, model_cache

_XML = """<mujoco><worldbody>
  <body name="box" pos="0 0 0.3"><freejoint/><geom type="box" size="0.05 0.05 0.05" mass="0.2"/></body>
  <body name="arm" pos="0.2 0 0.2"><joint name="hinge" type="hinge" axis="0 1 0"/>
    <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.02"/></body>
  <geom type="plane" size="1 1 0.1"/>
</worldbody><actuator><motor joint="hinge" gear="1"/></actuator></mujoco>"""


def _arrays(m: mujoco.MjModel) -> dict[str, bytes]:
    out = {}
    for name in dir(m):
        if name.startswith("_"):
            continue
        value = getattr(m, name, None)
        if isinstance(value, np.ndarray):
            out[name] = value.tobytes()
    return out


def _rollout(m: mujoco.MjModel, n: int = 200) -> bytes:
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(n):
        d.ctrl[:] = rng.normal(0.0, 1.0, m.nu)
        mujoco.mj_step(m, d)
    return d.qpos.tobytes() + d.qvel.tobytes()


def test_cached_model_equals_compiled(tmp_path):
    compiled = mujoco.MjModel.from_xml_string(_XML)
    first = model_cache.load_model(_XML, tmp_path)  # compiles and stores
    files = list(tmp_path.glob("*.mjb"))
    assert [p.name for p in files] == [f"{model_cache.key(_XML)}.mjb"]
    os.utime(files[0], (0, 0))
    second = model_cache.load_model(_XML, tmp_path)  # loads
    assert files[0].stat().st_mtime > 0  # a hit marks the model recently used
    for m in (first, second):
        assert _arrays(m) == _arrays(compiled)
        assert _rollout(m) == _rollout(compiled)
    assert not list(tmp_path.glob(".tmp-*"))


def test_key_depends_on_the_text():
    assert model_cache.key(_XML) == model_cache.key(_XML)
    assert model_cache.key(_XML) != model_cache.key(_XML.replace("0.3", "0.31"))


def test_corrupt_file_is_recompiled(tmp_path):
    path = tmp_path / f"{model_cache.key(_XML)}.mjb"
    path.write_bytes(b"not a model")
    m = model_cache.load_model(_XML, tmp_path)
    assert _arrays(m) == _arrays(mujoco.MjModel.from_xml_string(_XML))
    assert path.stat().st_size > 100  # replaced by the compiled model


def test_prune_keeps_the_most_recent(tmp_path):
    for i, name in enumerate(("a", "b", "c")):
        p = tmp_path / f"{name}.mjb"
        p.write_bytes(b"x" * 100)
        os.utime(p, (1000 + i, 1000 + i))
    deleted = model_cache.prune(tmp_path, limit=250)
    assert [p.name for p in deleted] == ["a.mjb"]
    assert sorted(p.name for p in tmp_path.glob("*.mjb")) == ["b.mjb", "c.mjb"]
    model_cache.prune(tmp_path, limit=1)  # the newest stays even over the bound
    assert [p.name for p in tmp_path.glob("*.mjb")] == ["c.mjb"]


def test_settings(monkeypatch, tmp_path):
    monkeypatch.setenv("B2FF_MODEL_CACHE", "off")
    assert model_cache.cache_dir() is None
    monkeypatch.setenv("B2FF_MODEL_CACHE", str(tmp_path / "models"))
    assert model_cache.cache_dir() == tmp_path / "models"
    monkeypatch.delenv("B2FF_MODEL_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert model_cache.cache_dir() == tmp_path / "b2ff" / "models"
    monkeypatch.setenv("B2FF_MODEL_CACHE_GB", "0.5")
    assert model_cache.max_bytes() == 2**29
    for bad in ("lots", "0", "-1"):
        monkeypatch.setenv("B2FF_MODEL_CACHE_GB", bad)
        with pytest.raises(ValueError, match="B2FF_MODEL_CACHE_GB"):
            model_cache.max_bytes()


def test_off_writes_nothing(monkeypatch, tmp_path):
    monkeypatch.setenv("B2FF_MODEL_CACHE", "off")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    model_cache.load_model(_XML)
    assert not list(tmp_path.rglob("*.mjb"))


def test_real_task_from_cache_steps_like_compiled(monkeypatch, tmp_path):
    """A LIBERO task built through the cache (compile + store, then load) against a build with the
    cache off: the same model arrays and the same state after 30 control steps of the fast step."""
    bddl = _libero.task_info("libero_object", 0)["bddl_file"]
    rng = np.random.default_rng(0)
    actions = np.clip(rng.normal(0.0, 0.4, (30, 7)), -1.0, 1.0)

    def run(setting: str) -> tuple[dict[str, bytes], bytes]:
        monkeypatch.setenv("B2FF_MODEL_CACHE", setting)
        env = _libero.make_raw_env(bddl, render=False)
        env.seed(0)
        env.reset()
        env.set_init_state(_libero.init_states("libero_object", 0)[0])
        for a in actions:
            env.step(a)
        sim = env.env.sim
        out = _arrays(sim.model._model), sim.data.qpos.tobytes() + sim.data.qvel.tobytes()
        env.close()
        return out

    off = run("off")
    stored = run(str(tmp_path))
    assert len(list(tmp_path.glob("*.mjb"))) == 1
    loaded = run(str(tmp_path))
    assert stored == off
    assert loaded == off
