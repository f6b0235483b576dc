"""core.pipelines.preview: one material-index rule and one preview procedure for the workstation and the CLI."""
import numpy as np
import pytest

from reflectlab.core.cli import main
from reflectlab.core.errors import Cancelled, FitError, ReflectLabError
from reflectlab.core.io.imageio import read_image, write_mask
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.material import Material
from reflectlab.core.pipelines.preview import material_index, preview_frames
from reflectlab.core.progress import CancelToken
from reflectlab.core.render.render import render_points, scan_render_scene
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import load_labels, load_truth, save_synth, synthesize
from test_synth import tiny_scene


def test_material_index_first_region_wins_and_one_unmasked_takes_the_rest():
    a = np.zeros((4, 5), bool)
    a[:2] = True
    b = np.zeros((4, 5), bool)
    b[1:3] = True
    m = [Material([0.1] * 3, [0] * 3, 1, n) for n in "abc"]
    index, mats = material_index([(a, m[0]), (None, m[2]), (b, m[1])], (4, 5))
    assert [x.name for x in mats] == ["a", "c", "b"]
    np.testing.assert_array_equal(index[:2], 0)       # a holds rows 0-1, also where b overlaps
    np.testing.assert_array_equal(index[2], 2)        # b takes row 2
    np.testing.assert_array_equal(index[3], 1)        # the unmasked material takes the rest
    index, _ = material_index([(b, m[1])], (4, 5))
    assert (index[0] == -1).all() and (index[1] == 0).all()
    with pytest.raises(ReflectLabError, match="both have no mask"):
        material_index([(None, m[0]), (None, m[1])], (4, 5))
    with pytest.raises(ReflectLabError, match="5x4 px"):
        material_index([(np.zeros((3, 3), bool), m[0])], (4, 5))


@pytest.fixture(scope="module")
def ball_scan(tmp_path_factory):
    d = tmp_path_factory.mktemp("preview")
    res = synthesize(load_scene(tiny_scene(d, width_px=64, height_px=48)), bounces=2, samples=32)
    folder = save_synth(res, d / "scan")
    truth = load_truth(folder)
    labels = load_labels(folder)
    regions = [(labels == o["label"], Material(o["material"]["Rd"], o["material"]["Rs"], o["material"]["n"],
                                               o["name"])) for o in truth["objects"]]
    att = truth["light"]["attenuation"]
    light = Light(np.array(truth["light"]["position_mm"]), None, Attenuation(att["kq"], att["kl"], att["kc"]))
    return d, folder, res.scan, regions, light


def test_preview_frames_refine_with_the_figures_of_every_frame(ball_scan):
    _, _, scan, regions, light = ball_scan
    frames = list(preview_frames(scan, regions, light, bounces=2, samples=8, max_samples=64, step=4))
    assert [f.metrics["samples"] for f in frames] == [8, 16, 32, 64]
    assert frames[-1].final and not any(f.final for f in frames[:-1])
    for f in frames:
        m = f.metrics
        assert m["pixels"] == int((f.rendered & scan.valid()).sum()) > 1000
        assert np.isfinite(m["rmse_codes"]) and m["max_codes"] >= m["rmse_codes"] > 0
        assert f.codes.shape == scan.image.shape and f.codes.dtype == scan.image.dtype
        np.testing.assert_array_equal(f.direct, frames[0].direct)
    # The fast renderer agrees with a per-pixel render of the same scan surface (the photo differs
    # more: a 64x48 scan's normals on a 40 mm ball are coarse).
    index, mats = material_index(regions, scan.shape)
    setup = scan_render_scene(scan, index, mats, light.position_mm, light.attenuation)
    res = render_points(setup.scene, setup.mesh.vertices_mm, setup.vertex_normals, setup.vertex_material,
                        scan.viewpoint_mm, bounces=2, samples=256)
    pv = setup.mesh.pixel_of_vertex
    per_pixel = np.zeros(scan.shape + (3,))
    per_pixel[pv[:, 0], pv[:, 1]] = res.total
    last, r = frames[-1], frames[-1].rendered
    assert np.abs(last.total - per_pixel)[r].mean() < 0.01 * per_pixel[r].mean()
    assert last.metrics["rmse_codes"] < 25, last.metrics
    # Interreflection is there (the ball lights the wall around it), and in the per-pixel render.
    assert last.indirect[r].max() > 0.01 * last.total[r].mean()
    np.testing.assert_allclose(last.indirect[r].mean(), (per_pixel - last.direct)[r].mean(), rtol=0.15)


def test_preview_cancel_and_errors(ball_scan):
    _, _, scan, regions, light = ball_scan
    token = CancelToken()
    gen = preview_frames(scan, regions, light, samples=8, max_samples=64, cancel=token)
    next(gen)
    token.cancel()
    with pytest.raises(Cancelled):
        next(gen)
    with pytest.raises(FitError, match="fit at least one region"):
        next(preview_frames(scan, [], light))
    nowhere = [(np.zeros(scan.shape, bool), regions[0][1])]
    with pytest.raises(FitError, match="no measured pixel"):
        next(preview_frames(scan, nowhere, light))


def test_cli_render_preview_prints_every_frame(ball_scan, capsys):
    d, folder, scan, regions, light = ball_scan
    light.save(d / "light.json")
    args = ["render", str(folder), "--light", str(d / "light.json"), "--preview", "--samples", "128",
            "-o", str(d / "p.png")]
    for i, (mask, mat) in enumerate(regions):
        mat.save(d / f"m{i}.json")
        write_mask(d / f"m{i}.png", mask)
        args += ["--material", f"{d / f'm{i}.json'}:{d / f'm{i}.png'}"]
    assert main(args) == 0
    out = capsys.readouterr().out
    frames = [line for line in out.splitlines() if line.startswith("frame ")]
    assert [int(line.split()[1]) for line in frames] == [64, 128]
    assert "photo vs render over" in frames[-1] and "3 bounce(s)" in out
    img = read_image(d / "p.png")
    assert img.shape == scan.image.shape
    # The same procedure as the GUI's: the last frame's codes are those of preview_frames.
    same = list(preview_frames(scan, regions, light, samples=64, max_samples=128))[-1]
    np.testing.assert_array_equal(img, same.codes)
    assert main(args + ["--mode", "paper"]) == 2
    assert "--preview renders the physical reading" in capsys.readouterr().err


def test_a_second_preview_of_the_scan_swaps_the_materials_only(ball_scan):
    import reflectlab.core.pipelines.preview as preview

    _, _, scan, regions, light = ball_scan
    first = next(preview_frames(scan, regions, light, bounces=1, samples=8, max_samples=16))
    cached = preview._LAST_SURFACE["entry"][2]
    other = [(m, Material(mat.Rd * 0.5, mat.Rs, mat.n, mat.name)) for m, mat in regions]
    again = next(preview_frames(scan, other, light, bounces=1, samples=8, max_samples=16))
    assert preview._LAST_SURFACE["entry"][2] is cached            # the geometry was kept
    # The same as a preview built from scratch with those materials.
    preview._LAST_SURFACE.clear()
    fresh = next(preview_frames(scan, other, light, bounces=1, samples=8, max_samples=16))
    np.testing.assert_allclose(again.total, fresh.total, rtol=1e-6, atol=1e-9)
    assert not np.allclose(again.total, first.total)


def test_render_regions_is_the_previews_frame_of_that_many_samples(ball_scan):
    from reflectlab.core.pipelines.preview import render_regions

    _, _, scan, regions, light = ball_scan
    once = render_regions(scan, regions, light, bounces=1, samples=8)
    frames = list(preview_frames(scan, regions, light, bounces=1, samples=8, max_samples=8))
    assert len(frames) == 1 and once.dtype == np.float64
    np.testing.assert_array_equal(once, frames[0].total)


def test_the_report_renders_through_the_preview_pipeline_and_the_writer_alone_does_not(ball_scan, tmp_path):
    # The report's files are written by io (core.io.export.report); the render is a procedure, which
    # core.pipelines.report hands it: without that renderer the writer leaves the figure out and says why.
    from reflectlab.core.io.export import report as files
    from reflectlab.core.pipelines import report as procedure
    from reflectlab.core.pipelines.preview import render_regions

    _, _, scan, regions, light = ball_scan
    inputs = lambda: files.ReportInputs([files.ReportRegion(m.name, m, mask) for mask, m in regions], scan=scan,
                                        light=light, render_samples=8, render_bounces=1)
    alone = files.write_report(tmp_path / "alone", inputs(), formats=("html",)).document["comparison"]
    assert alone == {"omitted": "no render given and no renderer to make one"}
    doc = procedure.write_report(tmp_path / "with", inputs(), formats=("html",)).document["comparison"]
    assert doc["render"] == "rendered for this report" and doc["samples"] == 8 and doc["pixels"] > 1000
    # the same figures as the writer given that render
    given = inputs()
    given.render_linear = render_regions(scan, regions, light, bounces=1, samples=8)
    same = files.write_report(tmp_path / "given", given, formats=("html",)).document["comparison"]
    assert same["rms_relative_pct"] == pytest.approx(doc["rms_relative_pct"], rel=1e-9)
