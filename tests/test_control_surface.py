"""The service's control surface as a careless or hostile peer would try it (issue 17, 1-3):
captures and reloads take no client path, only a query asking for them by name acts, and
a stray candidate token cannot stop the estimation.

The unit tests drive `service.capture_store` and `service.model_files` directly; the rest
run `hrm serve` in a child process against real Zenoh sessions on loopback.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from clients.health import query
from clients.sim import RobotPublisher
from service import schema
from service.capture_store import CaptureStore, capture_stem, default_capture_dir
from service.model_files import ModelFiles
from solver.kinematics import forward_kinematics
from solver.params import RobotParams
from tests.conftest import Client, free_port, publish_paired

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

BAD_NAMES = ["../evil", "/etc/passwd", "a/b", "..", ".hidden", "", "x" * 65, "a\\b", "a b", 5,
             "sub/../../x"]


# -- unit: the capture directory -------------------------------------------------------------
@pytest.mark.parametrize("name", BAD_NAMES)
def test_capture_names_that_could_leave_the_directory_are_refused(name) -> None:
    with pytest.raises(ValueError, match="not allowed: a file name only"):
        capture_stem(name)


def test_capture_names_become_capture_files() -> None:
    assert capture_stem("run3") == "capture-run3"
    assert capture_stem("run3.csv") == "capture-run3"
    assert capture_stem("capture-x") == "capture-x"


def test_default_capture_dir_is_the_state_directory(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    assert default_capture_dir() == tmp_path / "state" / "hrm" / "captures"
    monkeypatch.delenv("XDG_STATE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_capture_dir() == tmp_path / "home" / ".local" / "state" / "hrm" / "captures"
    assert Path.cwd() not in default_capture_dir().parents


def test_capture_files_are_never_overwritten(tmp_path) -> None:
    store = CaptureStore(tmp_path, keep=100)
    same_second = [store.new_file(None, "request") for _ in range(5)]
    named = [store.new_file("run", "request") for _ in range(3)]
    paths = same_second + named
    assert len(set(paths)) == len(paths)
    assert [p.name for p in named] == ["capture-run.csv", "capture-run-2.csv", "capture-run-3.csv"]
    assert all(p.parent == tmp_path and p.exists() for p in paths)


def test_captures_are_bounded_oldest_first_and_other_files_kept(tmp_path) -> None:
    (tmp_path / "mine.csv").write_text("a recording of the user's, not a capture\n")
    store = CaptureStore(tmp_path, keep=3, max_mb=0.0025)  # 2,500 bytes
    made = []
    for i in range(6):
        path = store.new_file(f"c{i}", "request")
        path.write_text("x" * 1000)
        os.utime(path, ns=(i * 10**9, i * 10**9))  # distinct ages whatever the clock's grain
        made.append(path)
        deleted = store.prune(path)
        assert path.exists() and path not in deleted
        left = store.files()
        assert len(left) <= 3 and sum(p.stat().st_size for p in left) <= 2500
    assert [p.name for p in store.files()] == ["capture-c4.csv", "capture-c5.csv"]
    assert (tmp_path / "mine.csv").exists()
    big = store.new_file("big", "request")
    big.write_text("x" * 10_000)
    store.prune(big)
    assert store.files() == [big]  # the newest is kept even alone above the bound


@pytest.mark.parametrize(("keep", "mb"), [(0, 1.0), (1.5, 1.0), (True, 1.0), (3, 0.0), (3, -1.0)])
def test_capture_bounds_must_be_sensible(tmp_path, keep, mb) -> None:
    with pytest.raises(ValueError, match="--capture-"):
        CaptureStore(tmp_path, keep=keep, max_mb=mb)


# -- unit: the model directory -----------------------------------------------------------------
def test_a_model_is_named_never_a_path(tmp_path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    (models / "fitted.toml").write_text(RobotParams().to_toml())
    (tmp_path / "outside.toml").write_text(RobotParams().to_toml())
    (models / "link.toml").symlink_to(tmp_path / "outside.toml")
    files = ModelFiles(models)
    assert files.path_of("fitted") == models.resolve() / "fitted.toml"
    assert files.path_of("fitted.toml") == models.resolve() / "fitted.toml"
    for name in [str(tmp_path / "outside.toml"), "../outside", "/etc/passwd", "a/b", 3]:
        with pytest.raises(ValueError, match="not allowed"):
            files.path_of(name)
    with pytest.raises(ValueError, match="links out of the --model-dir"):
        files.path_of("link")
    with pytest.raises(ValueError, match=r"no model 'other'.*models: fitted, link"):
        files.path_of("other")
    with pytest.raises(ValueError, match="has none"):
        ModelFiles(None).path_of("fitted")
    with pytest.raises(ValueError, match="not a directory"):
        ModelFiles(tmp_path / "outside.toml")


# -- the running service -----------------------------------------------------------------------
@pytest.fixture
def served(service_factory, client_factory, tmp_path: Path):
    """A service on a model file with a --model-dir and a capture directory of its own, a
    client, and a second of commands with paired measurements (so a capture has rows)."""
    p = RobotParams()
    models = tmp_path / "models"
    models.mkdir()
    (models / "nominal.toml").write_text(p.to_toml())
    (models / "softer.toml").write_text(p.replace(pretension=4.0).to_toml())
    captures = tmp_path / "captures"
    svc = service_factory("--model", str(models / "nominal.toml"), "--model-dir", str(models),
                          "--capture-dir", str(captures), "--capture-keep", "2")
    c = client_factory()
    c.wait_ready(timeout=60)  # a loaded machine imports slowly
    pub = RobotPublisher(c.session, c.keys.robot)
    L0 = np.full(4, p.cable_length)
    tip = forward_kinematics(p, np.zeros(p.n_joints)).tip
    publish_paired(pub, L0, tip, 40)
    deadline = time.monotonic() + 10
    while c.status()["counters"]["estimated"] < 20 and time.monotonic() < deadline:
        time.sleep(0.1)
    yield svc, c, captures, tmp_path
    pub.undeclare()


def counters(c) -> tuple[int, int]:
    """(captures written, reloads) by the service's status."""
    st = c.status()
    return len(st["health"]["captures"]), st["reloads"]


def test_a_wildcard_query_acts_on_nothing(served) -> None:
    """`hrm/**` is a discovery query: status and health answer it, capture and reload do not
    (they act only when asked by their exact key, with a payload)."""
    _, c, captures, _ = served
    assert counters(c) == (0, 0)
    for selector in ("hrm/**", f"hrm/{c.keys.robot}/estimator/*", "hrm/*/estimator/capture"):
        for payload in (None, schema.encode_map({})):
            keys = sorted(str(r.ok.key_expr) for r in c.session.get(selector, payload=payload,
                                                                   timeout=3.0) if r.ok)
            if selector == "hrm/**":
                assert c.keys.status in keys and c.keys.health in keys, keys
            assert c.keys.capture not in keys and c.keys.reload not in keys, (selector, keys)
    assert counters(c) == (0, 0)
    assert not captures.exists() or not list(captures.iterdir())
    # asked by name with no payload: refused with the reason, nothing done
    replies = [schema.decode_map(r.ok.payload.to_bytes())
               for r in c.session.get(c.keys.capture, timeout=3.0) if r.ok]
    assert len(replies) == 1 and not replies[0]["ok"] and "msgpack map" in replies[0]["error"]
    assert counters(c) == (0, 0)


def test_captures_take_a_name_at_most_and_stay_in_their_directory(served) -> None:
    _, c, captures, tmp = served
    rep = query(c.session, c.keys.capture, {"seconds": 5, "path": str(tmp / "evil.csv")}, 10)
    assert not rep["ok"] and "takes no path" in rep["error"]
    for bad in ("../evil", str(tmp / "evil"), "a/b"):
        rep = query(c.session, c.keys.capture, {"seconds": 5, "name": bad}, 10)
        assert not rep["ok"] and "not allowed" in rep["error"], rep
    assert not (tmp / "evil.csv").exists() and not (tmp / "evil").exists()
    assert counters(c)[0] == 0
    written = []
    for _ in range(3):  # the same name thrice within a second: three files, two kept
        rep = query(c.session, c.keys.capture, {"seconds": 5, "name": "run"}, 10)
        assert rep["ok"], rep
        written.append(Path(rep["path"]))
    assert [p.name for p in written] == ["capture-run.csv", "capture-run-2.csv", "capture-run-3.csv"]
    assert all(p.parent == captures.resolve() for p in written)
    assert sorted(p.name for p in captures.iterdir()) == ["capture-run-2.csv", "capture-run-3.csv"]
    assert rep["deleted"] == ["capture-run.csv"]
    assert written[2].read_text().startswith("t,L_0")


def test_reload_opens_only_the_models_it_was_given(served) -> None:
    _, c, _, tmp = served
    (tmp / "elsewhere.toml").write_text(RobotParams().to_toml())
    for bad in (str(tmp / "elsewhere.toml"), "/etc/passwd", "../elsewhere"):
        rep = query(c.session, c.keys.reload, {"model": bad}, 10)
        assert not rep["ok"] and "not allowed" in rep["error"] and "line" not in rep["error"], rep
    assert counters(c)[1] == 0
    (tmp / "models" / "broken.toml").write_text("n_joints = 10\nrolling_radius = 1e300\n")
    rep = query(c.session, c.keys.reload, {"model": "broken"}, 10)
    assert not rep["ok"] and "broken.toml line 2: rolling_radius must be positive" in rep["error"]
    assert "the running model (nominal" in rep["error"] and rep["error"].endswith("is kept"), rep
    assert counters(c)[1] == 0
    rep = query(c.session, c.keys.reload, {"model": "softer"}, 10)
    assert rep["ok"] and rep["model_path"].endswith("models/softer.toml"), rep
    assert c.status()["params"]["pretension"] == 4.0
    rep = query(c.session, c.keys.reload, {}, 10)  # re-read the current file
    assert rep["ok"] and rep["reloads"] == 2


# -- the election ------------------------------------------------------------------------------
def statuses(c) -> dict[int, dict]:
    """Every estimator's status that answers `c`, by pid."""
    out = {}
    for r in c.session.get(c.keys.status, timeout=2.0):
        if r.ok is not None:
            st = schema.decode_map(r.ok.payload.to_bytes())
            out[st["pid"]] = st
    return out


def test_a_stray_candidate_token_does_not_stop_the_estimation(service_factory, client_factory) -> None:
    """The attack of issue 17: a plain peer declares `.../estimator/candidate/0` (and a
    well-formed token naming itself, which answers no status).  The estimator stays active,
    keeps estimating, and says on `errors` that it ignores them."""
    svc = service_factory()
    c = client_factory()
    c.wait_ready(timeout=60)  # a loaded machine imports slowly
    c.send_lengths(np.full(4, RobotParams().cable_length))
    c.next_shape(timeout=10)
    live = c.session.liveliness()
    prefix = f"hrm/{c.keys.robot}/estimator/candidate"
    forged = f"{0:020d}-{c.session.zid()}-{'0' * 12}"  # "started first", by its own word
    tokens = [live.declare_token(f"{prefix}/0"), live.declare_token(f"{prefix}/{forged}")]
    try:
        errors = []
        deadline = time.monotonic() + 10
        while len([e for e in errors if "ignored" in e["error"]]) < 2 and time.monotonic() < deadline:
            try:
                errors.append(c.next_error(timeout=1.0))
            except Exception:  # queue.Empty: ask again until the deadline
                pass
        said = " | ".join(e["error"] for e in errors)
        assert "candidate token '0' ignored: not an estimator's candidate token" in said, said
        assert f"candidate token '{forged}' ignored: no estimator with that Zenoh id" in said, said
        before = c.status()["counters"]["estimated"]
        for _ in range(20):
            c.send_lengths(np.full(4, RobotParams().cable_length))
            time.sleep(0.02)
        c.next_shape(timeout=5)
        st = c.status()
        assert st["role"] == "active" and st["active_instance"] == st["instance"]
        assert st["counters"]["estimated"] >= before + 10
        assert set(st["ignored_candidates"]) == {"0", forged}
        assert st["candidates"] == [st["instance"]]
        assert c.alive()
    finally:
        for tok in tokens:
            tok.undeclare()
    assert svc.stop() == 0


def test_standby_says_who_won(service_factory, client_factory) -> None:
    """A second estimator of the same robot verifies the first, stands by, and says so on
    `errors` and in its status, naming the active instance."""
    first = service_factory()
    c = client_factory()
    c.wait_ready(timeout=60)  # a loaded machine imports slowly
    port = free_port()
    second = service_factory("--connect", first.endpoint, "--listen", f"tcp/127.0.0.1:{port}",
                             listen=False)
    c2 = Client(f"tcp/127.0.0.1:{port}", c.keys.robot)  # a peer of the second one
    try:
        def settled(sts: dict[int, dict]) -> bool:
            """Both answer, and the second has verified the first's token (a status query of
            its own, slow on a loaded machine) and stood by."""
            b = sts.get(second.proc.pid)
            return len(sts) == 2 and b["role"] == "standby" and len(b["candidates"]) == 2

        deadline = time.monotonic() + 60  # the second one starts slowly on a loaded machine
        while not settled(sts := {**statuses(c), **statuses(c2)}) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert set(sts) == {first.proc.pid, second.proc.pid}, sts
        a, b = sts[first.proc.pid], sts[second.proc.pid]
        assert a["role"] == "active" and b["role"] == "standby", (a["role"], b["role"])
        assert b["active_instance"] == a["instance"]
        assert sorted(b["candidates"]) == sorted([a["instance"], b["instance"]])
        assert a["robot_hash"] == b["robot_hash"] and a["instance"].endswith(a["robot_hash"])
        assert not a["ignored_candidates"] and not b["ignored_candidates"]
        assert f"standby: estimator {a['instance']} is active" in second.output()
    finally:
        c2.close()
    assert second.stop() == 0 and first.stop() == 0
