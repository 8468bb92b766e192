"""Shared test settings: strict JAX, PRNG keys, the real-data directory, a trained
smoke run."""

import contextlib
import fcntl
import json
import os
import pathlib
import subprocess
import sys

import jax
import pytest

import compile_flags


jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)
# A persistent compilation cache inside the clone keeps reruns fast.
_CACHE_DIR = pathlib.Path(__file__).resolve().parent.parent / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", str(_CACHE_DIR))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
# XLA without LLVM's optimisations and with its older loop emitter for fusions: the suite
# is mostly the compilation of small programs (a third less wall time on two cores, and
# the same tolerances pass). The models run as users run them with
# VTP_TEST_XLA_OPTIMIZE=1; the CLIs below inherit the choice.
if os.environ.get("VTP_TEST_XLA_OPTIMIZE", "0") in ("", "0"):
    jax.config.update("jax_disable_most_optimizations", True)
    os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
    compile_flags.add_compile_speed_flags(os.environ)
# The same cache for the CLIs the tests run as subprocesses (train.py, evaluate.py,
# vtp-predict): they compile the programs the in-process tests already compiled.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE_DIR))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent


def run_python(code: str, env: dict[str, str | None] | None = None, timeout: int = 120):
    """``code`` in a fresh CPU-only Python (warnings shown), for checks of process-wide
    settings; ``env`` sets (or, with None, unsets) variables. The finished process; a
    non-zero exit raises."""
    child = dict(os.environ, JAX_PLATFORMS="cpu")
    for name, value in (env or {}).items():
        if value is None:
            child.pop(name, None)
        else:
            child[name] = value
    return subprocess.run([sys.executable, "-W", "always", "-c", code], cwd=REPO_ROOT,
                          env=child, capture_output=True, text=True, timeout=timeout,
                          check=True)


def data_dir_path() -> pathlib.Path:
    """``VTP_DATA_DIR`` (default ``../shared/data`` relative to the repo root)."""
    return pathlib.Path(os.environ.get("VTP_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))


def require_data() -> bool:
    return os.environ.get("VTP_REQUIRE_DATA", "0") not in ("", "0", "false", "False")


@pytest.fixture(scope="module")
def fast_compiles():
    """Module-wide ``jax_disable_most_optimizations``: XLA optimisations cost more compile
    time than they save on tiny shapes (use with ``pytest.mark.usefixtures``)."""
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


@pytest.fixture
def optimized_compiles():
    """XLA optimisations on for one test (the opposite of ``fast_compiles``): for tests
    that run a real model over many frames, where compute outweighs compilation."""
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


@pytest.fixture
def key():
    """A fresh typed PRNG key (same seed in every test: tests are deterministic)."""
    return jax.random.key(0)


@pytest.fixture
def getkey():
    """Returns a function that yields a new independent key on each call."""
    state = {"key": jax.random.key(1234)}

    def _next():
        state["key"], sub = jax.random.split(state["key"])
        return sub

    return _next


@pytest.fixture
def data_dir():
    """The real-data folder; skips (or fails with VTP_REQUIRE_DATA=1) when absent."""
    path = data_dir_path()
    if not path.is_dir():
        msg = f"real data folder not found: {path} (set VTP_DATA_DIR)"
        if require_data():
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture
def data_file(data_dir):
    """``data_file("calibration/calibration_shelf.json")`` -> path, skip/fail if missing."""

    def _get(relative: str) -> pathlib.Path:
        path = data_dir / relative
        if not path.exists():
            msg = f"real data file missing: {path}"
            if require_data():
                pytest.fail(msg)
            pytest.skip(msg)
        return path

    return _get


@pytest.fixture
def check_heatmap_peaks():
    """``check(cameras, sample, io) -> checks``: for person 0 of a noise-free synthetic
    sample, every joint visible in a view peaks (amplitude 1) within a pixel of its
    projection, and every joint it does not see is blank. Returns the visible
    (view, joint) pairs checked."""
    import numpy as np

    from vtp_jax.data import heatmaps as hm
    from vtp_jax.data import rigs, synthetic

    def check(cameras, sample, io) -> list[tuple[int, int]]:
        joints = sample["joints_mm"][:1].astype(np.float64)
        uv, front = rigs.project_points_np(cameras, joints)
        vis2d = synthetic.visibility_2d(cameras, uv, front, io["input_wh"])
        hm_w, hm_h = io["heatmap_wh"]
        checked = []
        for v in range(vis2d.shape[0]):
            wh = np.asarray(cameras.image_wh)[v]
            uv_hm = hm.image_to_heatmap_np(uv[v, 0], wh, **io)
            for j in np.flatnonzero(vis2d[v, 0] & sample["joints_vis"][0]):
                row, col = np.unravel_index(np.argmax(sample["heatmaps"][v, j]), (hm_h, hm_w))
                assert abs(col - uv_hm[j, 0]) <= 1.0 and abs(row - uv_hm[j, 1]) <= 1.0
                assert sample["heatmaps"][v, j].max() == pytest.approx(1.0)
                checked.append((v, int(j)))
            for j in np.flatnonzero(~vis2d[v, 0]):
                assert sample["heatmaps"][v, j].max() == 0.0
        return checked

    return check


@contextlib.contextmanager
def _file_lock(path: pathlib.Path):
    """An exclusive ``flock`` on ``path`` (created if missing), released on exit."""
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _smoke_run(tmp_path_factory) -> tuple[pathlib.Path, dict]:
    """Trains the shared 3-step smoke run once per pytest run (see ``smoke_run``)."""
    from configs import smoke
    from vtp_jax.training import experiment

    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = tmp_path_factory.getbasetemp().parent  # this run's, shared by its workers
    else:
        root = tmp_path_factory.getbasetemp() / "shared"
        root.mkdir(exist_ok=True)
    workdir, done = root / "smoke_run_3_steps", root / "smoke_run_3_steps.json"
    with _file_lock(root / "smoke_run_3_steps.lock"):
        if not done.is_file():
            result = experiment.train_and_evaluate(smoke.get_config("steps=3"), workdir)
            tmp = done.with_suffix(".tmp")
            tmp.write_text(json.dumps(result))
            tmp.replace(done)
    return workdir, json.loads(done.read_text())


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """``(workdir, final evaluation dict)`` of one 3-step ``configs/smoke.py`` run, shared by
    every test file of the session. Treat it as read-only (copy it to change it).

    Under pytest-xdist the workers of one run share a base folder: the first worker to
    ask trains the run under a file lock and the others wait for it, instead of each
    tracing and training the same model again (the most expensive fixture of the suite).
    """
    return _smoke_run(tmp_path_factory)


@pytest.fixture(scope="session", autouse=True)
def _smoke_run_first_on_gw0(request, tmp_path_factory):
    """Under xdist, worker gw0 trains the smoke run before its first test when any
    collected test needs it: the files that use it (test_end_to_end, test_predict) come
    up together late in the run, and the worker that would wait for it (45 s idle with a
    cold compilation cache) finds it done instead."""
    if os.environ.get("PYTEST_XDIST_WORKER") == "gw0" and any(
            "smoke_run" in getattr(item, "fixturenames", ()) for item in request.session.items):
        _smoke_run(tmp_path_factory)
