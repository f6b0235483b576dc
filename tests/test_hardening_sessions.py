"""Hostile session folders and archives, crashes during saves, two processes on one session.

Regression tests of issue 17 ("Sessions"): paths confined to the session,
extraction and array budgets, manifest validation, the crash-consistent
replace (a crash injected at every step of every atomic write), temp cleanup,
per-process autosave slots with a lock.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from reflectlab.core.io import jsonio
from reflectlab.core.errors import FormatError, ReflectLabError
from reflectlab.core.io.imageio import write_png
from reflectlab.core.io.scan_io import load_scan, save_scan
from reflectlab.core.model.session import AutosaveStore, Preview, Session, lock_path


@pytest.fixture
def session(small_scan):
    s = Session()
    name = s.add_scan(small_scan, "object", "obj")
    mask = np.zeros(small_scan.shape, bool)
    mask[2:6, 3:8] = True
    s.add_region(name, mask=mask, name="white")
    s.set_preview(Preview(name, np.ones(small_scan.shape + (3,), np.float32),
                          np.zeros(small_scan.shape + (3,), np.uint8), {"rmse_codes": 1.0}))
    return s


def _edit(folder, fn):
    doc = json.loads((folder / "session.json").read_text())
    fn(doc)
    (folder / "session.json").write_text(json.dumps(doc))


# -- paths confined to the session ------------------------------------------------------------
@pytest.mark.parametrize("field, value", [
    ("folder", "/etc"), ("folder", "../outside"), ("folder", "scans/../../outside"), ("folder", "C:\\x"),
    ("light", "/etc/passwd"), ("light", "../light.json"), ("mask", "../../m.png"),
])
def test_manifest_paths_outside_the_session_are_refused(session, tmp_path, field, value):
    folder = session.save(tmp_path / "s.rlsession")
    outside = tmp_path / "outside"
    save_scan(session.scans["obj-1"].scan, outside)

    def change(doc):
        if field == "folder":
            doc["scans"][0]["folder"] = value
        elif field == "mask":
            doc["regions"][0]["mask"] = value
        else:
            doc["light"] = value
    _edit(folder, change)
    with pytest.raises(FormatError, match="not a path inside the session"):
        Session.load(folder)


def test_symlinks_inside_a_session_are_refused(session, tmp_path):
    folder = session.save(tmp_path / "s.rlsession")
    secret = tmp_path / "secret.png"
    write_png(secret, np.zeros((10, 12), np.uint8))
    mask = folder / "regions" / "1.mask.png"
    mask.unlink()
    mask.symlink_to(secret)
    with pytest.raises(FormatError, match="symbolic link"):
        Session.load(folder)


def test_archive_with_outside_paths_or_links_is_refused(session, tmp_path):
    z = session.save(tmp_path / "s.zip", remember=False)
    for name in ("../evil.txt", "/abs.txt", "a/../../evil.txt"):
        bad = tmp_path / "bad.zip"
        bad.write_bytes(z.read_bytes())
        with zipfile.ZipFile(bad, "a") as zz:
            zz.writestr(name, "x")
        with pytest.raises(FormatError, match="path outside itself"):
            Session.load(bad)
    link = tmp_path / "link.zip"
    link.write_bytes(z.read_bytes())
    with zipfile.ZipFile(link, "a") as zz:
        info = zipfile.ZipInfo("regions/evil")
        info.external_attr = (0o120777 << 16)
        zz.writestr(info, "/etc/passwd")
    with pytest.raises(FormatError, match="symbolic link"):
        Session.load(link)
    assert not (tmp_path / "evil.txt").exists()


# -- budgets ------------------------------------------------------------------------------------
def test_zip_bomb_is_refused_before_extracting(session, tmp_path):
    z = session.save(tmp_path / "s.zip", remember=False)
    bomb = tmp_path / "bomb.zip"
    bomb.write_bytes(z.read_bytes())
    with zipfile.ZipFile(bomb, "a", zipfile.ZIP_DEFLATED) as zz:
        with zz.open("padding.bin", "w", force_zip64=True) as fh:
            chunk = b"\0" * (1 << 20)
            for _ in range(80):  # 80 MiB of zeros: about 80 KB compressed
                fh.write(chunk)
    assert bomb.stat().st_size < 2_000_000
    with pytest.raises(FormatError, match="more than the .* it may expand to"):
        Session.load(bomb)


def test_preview_npz_declaring_a_huge_array_is_refused(session, tmp_path):
    import io

    from numpy.lib import format as npformat

    folder = session.save(tmp_path / "s.rlsession")
    buf = io.BytesIO()
    npformat.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (20000, 20000, 3)})
    with zipfile.ZipFile(folder / "previews" / "obj-1.npz", "w", zipfile.ZIP_DEFLATED) as zz:
        zz.writestr("total.npy", buf.getvalue() + b"\0" * 1000)
        zz.writestr("rgb.npy", buf.getvalue())
    with pytest.raises(FormatError, match=r"has shape \(20000, 20000, 3\), expected \(10, 12, 3\)"):
        Session.load(folder)


# -- manifest fields --------------------------------------------------------------------------
MALFORMED = [
    (lambda d: d.update(scans="x"), "'scans' must be a list"),
    (lambda d: d.update(scans=[5]), r"scans\[0\] must be an object"),
    (lambda d: d["scans"][0].update(name=["x"]), r"scans\[0\].name must be text"),
    (lambda d: d["scans"][0].update(name="../x"), "not a unique plain scan name"),
    (lambda d: d["scans"][0].pop("name"), "lacks the required key 'name'"),
    (lambda d: d["regions"][0].update(id="1"), r"regions\[0\].id must be an integer"),
    (lambda d: d["regions"][0].update(id=1.5), r"regions\[0\].id must be a whole number"),
    (lambda d: d["regions"][0].update(scan=None), "refers to scan None"),
    (lambda d: d["regions"][0].update(purpose="x"), "purpose 'x' is not one of"),
    (lambda d: d["regions"][0].update(endpoints_px=[[1, "a"]]), "endpoints_px"),
    (lambda d: d["regions"][0].update(endpoints_px=[[1, 2]] * 3), "at most two"),
    (lambda d: d["regions"][0].update(settings={"beta_threshold_deg": "20"}), "beta_threshold_deg must be a number"),
    (lambda d: d["regions"][0].update(settings={"scales_px": [0]}), "scales_px must be >= 1"),
    (lambda d: d["regions"][0].update(settings={"highlight": 1}), "highlight must be true or false"),
    (lambda d: d["regions"][0].update(fit_stale="no"), "fit_stale must be true or false"),
    (lambda d: d["regions"][0].update(mask=7), r"regions\[0\].mask must be a relative path"),
    (lambda d: d.update(previews=[{"scan": "nope", "file": "x"}]), "refers to scan 'nope'"),
    (lambda d: d["previews"][0].update(metrics=[1]), "metrics must be an object"),
    (lambda d: d.update(compensations=[{"scan": "obj-1", "summary": {"regions": [1]}}]), "regions must be an object"),
    (lambda d: d.update(next_region_id=-3), "next_region_id must be >= 1"),
    (lambda d: d.update(light_position=[1, 2]), "light_position must be an object"),
    (lambda d: d.update(attenuation_fit={"a": float("inf")}), "not valid JSON|is inf|finite"),
]


@pytest.mark.parametrize("change, message", MALFORMED)
def test_malformed_manifest_fields_give_format_errors(session, tmp_path, change, message):
    folder = session.save(tmp_path / "s.rlsession")
    doc = json.loads((folder / "session.json").read_text())
    change(doc)
    (folder / "session.json").write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=message):
        Session.load(folder)


def test_fuzzed_manifests_raise_only_format_errors(session, tmp_path):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    folder = session.save(tmp_path / "s.rlsession")
    base = json.loads((folder / "session.json").read_text())
    values = st.recursive(st.none() | st.booleans() | st.integers(-2 ** 40, 2 ** 40) | st.floats(allow_nan=False)
                          | st.text(max_size=6) | st.sampled_from(["obj-1", "../x", "/etc", "regions/1.mask.png"]),
                          lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                                      max_size=3), max_leaves=6)
    paths = st.sampled_from([("scans", 0, "name"), ("scans", 0, "folder"), ("scans", 0, "kind"), ("regions", 0, "id"),
                             ("regions", 0, "scan"), ("regions", 0, "mask"), ("regions", 0, "settings"),
                             ("regions", 0, "endpoints_px"), ("regions", 0, "fit"), ("previews", 0, "file"),
                             ("previews", 0, "scan"), ("light",), ("next_region_id",), ("compensations",),
                             ("regions",), ("scans",), ("previews", 0, "metrics")])

    @settings(max_examples=150, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(st.tuples(paths, values), min_size=1, max_size=3))
    def run(edits):
        doc = json.loads(json.dumps(base))
        for path, value in edits:
            node = doc
            for key in path[:-1]:
                if isinstance(key, int):
                    node = node[key] if isinstance(node, list) and len(node) > key else None
                else:
                    node = node.get(key) if isinstance(node, dict) else None
                if node is None:
                    break
            if isinstance(node, dict):
                node[path[-1]] = value
        (folder / "session.json").write_text(json.dumps(doc))
        try:
            Session.load(folder)
        except ReflectLabError:
            pass
    run()


# -- crash-consistent saves ------------------------------------------------------------------
def _steps_of(fn):
    seen = []
    jsonio._crash_hook = seen.append
    try:
        fn()
    finally:
        jsonio._crash_hook = None
    return seen


def _crash_at(k, fn):
    """Run ``fn`` in a forked child that dies (os._exit, no cleanup) at its k-th atomic-write step."""
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        count = [0]

        def hook(name):
            count[0] += 1
            if count[0] == k:
                os._exit(17)
        jsonio._crash_hook = hook
        try:
            fn()
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    return os.WEXITSTATUS(status)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the crash is injected in a forked process")
def test_crash_at_every_step_of_a_session_save_leaves_the_old_or_the_new(session, tmp_path):
    path = tmp_path / "s.rlsession"
    session.save(path)
    old = Session.load(path)
    old_regions = len(old.regions)
    session.add_region("obj-1", name="second")
    steps = _steps_of(lambda: session.save(path, remember=False))
    assert {"file written", "file synced", "file renamed", "folder written", "folder staged",
            "old folder moved aside", "folder renamed"} <= set(steps)
    old.save(path, remember=False)
    outcomes = set()
    for k in range(1, len(steps) + 1):
        # the process dies at step k of saving the new state over the old one
        assert _crash_at(k, lambda: session.save(path, remember=False)) == 17
        back = Session.load(path)  # finds (recovers) the old or the new tree, never nothing or a mixture
        assert len(back.regions) in (old_regions, old_regions + 1), k
        outcomes.add(len(back.regions))
        leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".s.rlsession")
                     and not p.name.endswith(".lock")]
        assert leftovers == [], (k, leftovers)
        old.save(path, remember=False)
    assert outcomes == {old_regions, old_regions + 1}


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the crash is injected in a forked process")
def test_crash_at_every_step_of_a_scan_save_and_a_file_write(small_scan, tmp_path):
    path = tmp_path / "scan"
    save_scan(small_scan, path)
    other = load_scan(path)
    other.meta.exposure = 2.0
    total = len(_steps_of(lambda: save_scan(other, path)))
    for k in range(1, total + 1):
        _crash_at(k, lambda: save_scan(other, path))
        assert load_scan(path).meta.exposure in (1.0, 2.0)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["scan"], k
    target = tmp_path / "light.json"
    jsonio.atomic_write_json(target, {"a": 1})
    total = len(_steps_of(lambda: jsonio.atomic_write_json(target, {"a": 2})))
    assert total == 3
    for k in range(1, total + 1):
        _crash_at(k, lambda: jsonio.atomic_write_json(target, {"a": 2}))
        assert json.loads(target.read_text())["a"] in (1, 2)
        jsonio.remove_stale_temps(target)  # what every later write of it does first
        assert sorted(p.name for p in tmp_path.iterdir()) == ["light.json", "scan"], k


def test_recover_folder_finishes_an_interrupted_replace(tmp_path):
    target = tmp_path / "s"
    (tmp_path / ".s.new").mkdir()
    (tmp_path / ".s.new" / "f").write_text("new")
    (tmp_path / ".s.old").mkdir()
    assert jsonio.recover_folder(target) == "restored the new"
    assert (target / "f").read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    os.rename(target, tmp_path / ".s.old")
    assert jsonio.recover_folder(target) == "restored the old"


def test_stale_temps_of_dead_writers_are_removed_live_ones_kept(tmp_path):
    target = tmp_path / "s"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    (tmp_path / f".s.{dead}.abc.tmp").mkdir()
    (tmp_path / f".s.{os.getpid()}.abc.tmp").mkdir()
    removed = jsonio.remove_stale_temps(target)
    assert [p.name for p in removed] == [f".s.{dead}.abc.tmp"]
    assert (tmp_path / f".s.{os.getpid()}.abc.tmp").exists()


def test_class_map_of_another_fit_is_refused(tmp_path):
    from reflectlab.core.model.material import Material
    from reflectlab.core.model.fit_result import read_class_map

    write_png(tmp_path / "m.classes.png", np.ones((4, 4), np.uint8))
    import hashlib

    digest = hashlib.sha256((tmp_path / "m.classes.png").read_bytes()).hexdigest()
    doc = {"class_map": "m.classes.png", "class_map_sha256": digest}
    assert read_class_map(tmp_path / "m.json", doc).shape == (4, 4)
    write_png(tmp_path / "m.classes.png", np.zeros((4, 4), np.uint8))  # a later fit's map, then a crash
    with pytest.raises(FormatError, match="is not the class map written with"):
        read_class_map(tmp_path / "m.json", doc)
    assert Material([0.1] * 3, [0.1] * 3, 5.0).name == ""


# -- two processes ------------------------------------------------------------------------------
_HOLDER = """
import sys, time
from reflectlab.core.model.session import Session
s = Session()
print(s.hold(sys.argv[1]), flush=True)
time.sleep(60)
"""


def test_a_session_held_by_another_process_is_not_saved_over(session, tmp_path):
    path = session.save(tmp_path / "s.rlsession")
    child = subprocess.Popen([sys.executable, "-c", _HOLDER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "None"  # the child holds it
        warning = Session.load(path).hold(path)
        assert warning and f"process {child.pid}" in warning
        with pytest.raises(FormatError, match=f"open in another ReflectLab \\(process {child.pid}"):
            session.save(path)
        session.save(tmp_path / "other.rlsession")  # under another name it saves
    finally:
        child.kill()
        child.wait()
    assert session.hold(path) is None  # the lock died with its process
    session.save(path)
    session.release()
    assert lock_path(path).name == ".s.rlsession.lock"


def test_two_autosave_stores_never_touch_each_other(session, tmp_path):
    a, b = AutosaveStore(tmp_path / "auto"), AutosaveStore(tmp_path / "auto")
    for _ in range(3):
        a.save(session)
        b.save(session)
    assert len(a.available()) == 2 and len(b.available()) == 2
    assert a.available()[0].parent != b.available()[0].parent
    a.clear()
    assert a.available() == [] and len(b.available()) == 2  # clearing one window's keeps the other's
    b.close()


_AUTOSAVER = """
import sys
from reflectlab.core.model.session import AutosaveStore, Session
from reflectlab.core.io.scan_io import load_scan
s = Session()
s.add_scan(load_scan(sys.argv[2]), "object", "obj")
AutosaveStore(sys.argv[1]).save(s)
print("saved", flush=True)
import os; os._exit(9)   # dies without a clean exit
"""


def test_autosave_of_a_process_that_died_is_offered_and_adopted(small_scan, tmp_path):
    save_scan(small_scan, tmp_path / "scan")
    out = subprocess.run([sys.executable, "-c", _AUTOSAVER, str(tmp_path / "auto"), str(tmp_path / "scan")],
                         capture_output=True, text=True)
    assert "saved" in out.stdout, out.stderr
    store = AutosaveStore(tmp_path / "auto")
    assert len(store.available()) == 1 and store.others_running() == []
    rec = store.recover()
    assert list(rec.scans) == ["obj-1"] and rec.dirty
    store.clear()
    assert store.available() == [] and [p for p in (tmp_path / "auto").iterdir()] == []


def test_outputs_honour_the_umask_and_keep_a_replaced_files_mode(small_scan, session, tmp_path):
    old = os.umask(0o022)
    try:
        jsonio.atomic_write_json(tmp_path / "light.json", {"a": 1})
        assert (tmp_path / "light.json").stat().st_mode & 0o777 == 0o644
        save_scan(small_scan, tmp_path / "scan")
        assert (tmp_path / "scan").stat().st_mode & 0o777 == 0o755
        assert (tmp_path / "scan" / "points.npy").stat().st_mode & 0o777 == 0o644
        session.save(tmp_path / "s.rlsession", remember=False)
        assert (tmp_path / "s.rlsession").stat().st_mode & 0o777 == 0o755
        assert (tmp_path / "s.rlsession" / "regions" / "1.mask.png").stat().st_mode & 0o777 == 0o644
        os.umask(0o027)
        jsonio.atomic_write_json(tmp_path / "new.json", {"a": 1})
        assert (tmp_path / "new.json").stat().st_mode & 0o777 == 0o640
        os.chmod(tmp_path / "light.json", 0o664)  # the mode of a file it replaces is kept
        jsonio.atomic_write_json(tmp_path / "light.json", {"a": 2})
        assert (tmp_path / "light.json").stat().st_mode & 0o777 == 0o664
        os.chmod(tmp_path / "scan", 0o775)
        save_scan(small_scan, tmp_path / "scan")
        assert (tmp_path / "scan").stat().st_mode & 0o777 == 0o775
    finally:
        os.umask(old)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the crash is injected in a forked process")
def test_crash_at_every_step_of_an_autosave_leaves_one_to_recover(session, tmp_path):
    folder = tmp_path / "auto"
    first = AutosaveStore(folder)
    first.save(session)
    first.close()  # as if that window had died: its slot is an orphan now
    session.add_region("obj-1", name="second")

    def autosave():
        AutosaveStore(folder).save(session)
    total = len(_steps_of(lambda: AutosaveStore(tmp_path / "probe").save(session)))
    assert total > 10
    for k in range(1, total + 1):
        assert _crash_at(k, autosave) == 17
        rec = AutosaveStore(folder).recover()  # a later start finds a complete autosave
        assert len(rec.regions) in (1, 2), k


def test_session_whose_scans_together_exceed_memory_is_refused(session, tmp_path, monkeypatch):
    from reflectlab.core import limits

    folder = session.save(tmp_path / "s.rlsession")
    assert Session.load(folder).scans
    # each scan would pass on its own; the manifests' sizes add up past the budget
    monkeypatch.setattr(limits, "available_memory_bytes", lambda: 10 * 12 * 64)
    with pytest.raises(FormatError, match="its 1 scans needs .* of memory"):
        Session.load(folder)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the crash is injected in a forked process")
def test_crash_at_every_step_of_a_zip_save_leaves_the_old_or_the_new(session, tmp_path):
    path = tmp_path / "s.zip"
    session.save(path, remember=False)
    old = Session.load(path)
    session.add_region("obj-1", name="second")
    total = len(_steps_of(lambda: session.save(path, remember=False)))
    old.save(path, remember=False)
    seen = set()
    for k in range(1, total + 1):
        assert _crash_at(k, lambda: session.save(path, remember=False)) == 17
        seen.add(len(Session.load(path).regions))
        old.save(path, remember=False)  # the next save (the old state again) cleans the dead writer's temporaries
        assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")) == ["s.zip"], k
    assert seen == {1, 2}
