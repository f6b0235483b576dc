"""Tests of the fast view path (receiver_step / render_progressive) against analytic and per-pixel renders."""
import numpy as np
import pytest

from reflectlab.core.errors import Cancelled, ReflectLabError
from reflectlab.core.model.light_model import Attenuation
from reflectlab.core.model.material import Material
from reflectlab.core.progress import CancelToken
from reflectlab.core.render.render import (PinholeCamera, RenderScene, SurfaceGrid, render_progressive,
                                    render_progressive_points, render_view)
from reflectlab.core.lab.scene import rotation_from_normal, tessellate_box
from test_render import ATT, disc_mesh, sphere_scene


@pytest.mark.parametrize("bounces", [1, 2, 3])
def test_furnace_inside_the_sphere_through_coarse_receivers(bounces):
    rho = 0.6
    scene, _ = sphere_scene(rho=rho)
    cam = PinholeCamera([10, 20, 5], [0, 0, -100], [0, 1, 0], 40, 30, 60)
    view = render_view(scene, cam, bounces=bounces, samples=64, receiver_step=3)
    assert view.hit.all()
    L = ATT.L(np.linalg.norm(view.points_mm.reshape(-1, 3), axis=1)).reshape(30, 40, 3)
    np.testing.assert_allclose(view.direct, L * rho, rtol=1e-9)
    np.testing.assert_allclose(view.total, L * rho * sum(rho ** i for i in range(bounces + 1)), rtol=2e-3)
    for b, img in enumerate(view.bounce_images):
        np.testing.assert_allclose(img, L * rho ** (b + 2), rtol=2e-3)


def wall_scene(receiver):
    """A receiving floor (material 0) beside a lit vertical grey disc (material 1)."""
    fv, ff, fn = tessellate_box([0, 0, -5], [300, 300, 10], np.eye(3), cell_mm=5)
    wv, wf, wn = disc_mesh([0, 100, 60], 60, [0, -1, 0], rings=20, segments=120)
    grey = Material([0.8, 0.6, 0.4], [0.0] * 3, 1)
    return RenderScene(np.vstack([fv, wv]), np.vstack([ff, wf + len(fv)]), np.vstack([fn, wn]),
                       np.concatenate([np.zeros(len(ff), int), np.ones(len(wf), int)]),
                       [receiver, grey], [0, -100, 100], ATT)


@pytest.mark.parametrize("receiver", [Material([0.7] * 3, [0.0] * 3, 1), Material([0.5] * 3, [0.3] * 3, 20)])
def test_coarse_receivers_agree_with_the_per_pixel_gather(receiver):
    scene = wall_scene(receiver)
    cam = PinholeCamera([0, -150, 250], [0, 40, 0], [0, 1, 0], 48, 36, 40)
    ref = render_view(scene, cam, samples=512, seed=1)
    floor = (ref.face >= 0) & (scene.face_material[np.maximum(ref.face, 0)] == 0)
    scale = ref.total[floor].mean()
    for step in (2, 4):
        fast = render_view(scene, cam, samples=512, receiver_step=step, seed=2)
        np.testing.assert_array_equal(fast.direct, ref.direct)
        a, b = fast.indirect[floor].mean(axis=0), ref.indirect[floor].mean(axis=0)
        assert np.all(a > 0.02 * scale)
        # Refined where the corners disagree, the interpolation keeps the floor's mean
        # interreflection within 3 % (unrefined bilinear interpolation is ~5 % high here).
        np.testing.assert_allclose(a, b, rtol=0.03)
        assert np.abs(fast.total[floor] - ref.total[floor]).mean() < 0.01 * scale
    assert fast.result.rays_cast < 0.5 * ref.result.rays_cast


def test_progressive_frames_double_samples_and_cancel():
    scene = wall_scene(Material([0.7] * 3, [0.0] * 3, 1))
    cam = PinholeCamera([0, -150, 250], [0, 40, 0], [0, 1, 0], 32, 24, 40)
    frames = list(render_progressive(scene, cam, samples=8, max_samples=64, step=2))
    assert [f.samples for f in frames] == [8, 16, 32, 64]
    assert frames[-1].final and not frames[0].final
    total, direct, indirect, samples = frames[-1]
    np.testing.assert_allclose(total, direct + indirect)
    assert samples == 64 and indirect.max() > 0
    # Every frame has the same exact direct light.
    for f in frames:
        np.testing.assert_array_equal(f.direct, direct)
    token = CancelToken()
    gen = render_progressive(scene, cam, samples=8, max_samples=64, step=2, cancel=token)
    next(gen)
    token.cancel()
    with pytest.raises(Cancelled):
        next(gen)


def test_fast_path_is_deterministic_across_threads_and_checks_settings():
    scene = wall_scene(Material([0.7] * 3, [0.0] * 3, 1))
    cam = PinholeCamera([0, -150, 250], [0, 40, 0], [0, 1, 0], 32, 24, 40)
    a = render_view(scene, cam, samples=16, receiver_step=2, threads=1)
    b = render_view(scene, cam, samples=16, receiver_step=2, threads=2)
    np.testing.assert_array_equal(a.total, b.total)
    with pytest.raises(ReflectLabError, match="receiver_step needs mode physical"):
        render_view(scene, cam, receiver_step=2, secondary_shadows="exact")
    with pytest.raises(ReflectLabError, match="receiver step"):
        render_view(scene, cam, receiver_step=0)
    assert rotation_from_normal([0, 0, 1]).shape == (3, 3)


# -- next to other surfaces (issue 15 item 2) ------------------------------------------
def crevice_scene():
    """A white floor and a red wall leaning over it (60 deg crevice), both glossy."""
    fv, ff, fn = tessellate_box([0, 0, -5], [200, 200, 10], np.eye(3), cell_mm=4)
    ang = np.radians(120)
    rot = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
    wv, wf, wn = tessellate_box([0, 0, 0], [200, 120, 6], rot, cell_mm=4)
    wv = wv + np.array([0, 60 * np.cos(ang), 60 * np.sin(ang)]) + rot @ np.array([0, 0, 3.0])
    white = Material([0.9, 0.9, 0.9], [0.1] * 3, 60)
    red = Material([0.9, 0.4, 0.3], [0.05] * 3, 30)
    return RenderScene(np.vstack([fv, wv]), np.vstack([ff, wf + len(fv)]), np.vstack([fn, wn]),
                       np.concatenate([np.zeros(len(ff), int), np.ones(len(wf), int)]), [white, red],
                       [30, -150, 150], ATT)


CREVICE_CAM = PinholeCamera([0, -160, 120], [0, 20, 10], [0, 0, 1], 48, 36, 50)


def worst_block(image, ref, hit, size=5):
    """Largest |mean(image - ref)| / mean(ref) over the size x size blocks of hit pixels (channel mean)."""
    from scipy import ndimage

    k = np.ones((size, size))
    d = np.where(hit, (image - ref).mean(axis=2), 0.0)
    t = np.where(hit, ref.mean(axis=2), 0.0)
    full = ndimage.convolve(hit.astype(float), k, mode="constant") > size * size - 0.5
    num, den = ndimage.convolve(d, k, mode="constant"), ndimage.convolve(t, k, mode="constant")
    return float(np.where(full, np.abs(num) / np.maximum(den, 1e-12), 0.0).max())


def test_crevice_last_frame_agrees_with_the_per_pixel_render_in_every_block(monkeypatch):
    import reflectlab.core.render.render as render

    scene = crevice_scene()
    ref = render_view(scene, CREVICE_CAM, bounces=2, samples=512, seed=3)
    assert ref.indirect.sum() > 0.2 * ref.total.sum()     # a real crevice: a quarter is interreflection
    frames = list(render_progressive(scene, CREVICE_CAM, bounces=2, samples=32, max_samples=512, step=8, seed=4))
    last = frames[-1]
    np.testing.assert_allclose(last.direct, ref.direct, rtol=1e-12, atol=1e-15)
    # The goal: no 5x5 block off by more than 1.5 % of its total (two 512-sample per-pixel
    # renders differ by up to 0.7 % here).
    assert worst_block(last.total, ref.total, ref.hit) < 0.015
    assert 0 < last.glossy_pixels < ref.hit.sum()
    # Without the refinement next to the other surface (lost corners, Ward's distance) the
    # strips along the contact stay biased: this test would fail.
    monkeypatch.setattr(render, "_NEAR_RATIO", 1e9)
    assign = render._FastView._assign

    def keep_lost_corners(self, sub, step, *args, **kwargs):
        assign(self, sub, step, *args, **kwargs)
        self.lost[sub] = False

    monkeypatch.setattr(render._FastView, "_assign", keep_lost_corners)
    old = list(render_progressive(scene, CREVICE_CAM, bounces=2, samples=32, max_samples=512, step=8, seed=4))[-1]
    assert worst_block(old.total, ref.total, ref.hit) > 0.05


def test_given_surface_points_render_as_the_camera_hits():
    scene = crevice_scene()
    cam = PinholeCamera([0, -160, 120], [0, 20, 10], [0, 0, 1], 40, 30, 50)
    view = render_view(scene, cam, bounces=0)
    mat = np.where(view.hit, scene.face_material[np.maximum(view.face, 0)], -1)
    surface = SurfaceGrid(view.points_mm, view.normals, mat, cam.eye_mm)
    a = list(render_progressive(scene, cam, bounces=1, samples=16, max_samples=32, step=4, seed=1))
    b = list(render_progressive_points(scene, surface, bounces=1, samples=16, max_samples=32, step=4, seed=1))
    assert len(a) == len(b) == 2
    np.testing.assert_allclose(b[-1].direct, view.direct, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(b[-1].total, a[-1].total, rtol=1e-9, atol=1e-12)
    with pytest.raises(ReflectLabError, match="material that the render scene does not have"):
        next(render_progressive_points(scene, SurfaceGrid(view.points_mm, view.normals, mat + 5, cam.eye_mm)))


def test_glossy_gather_per_pixel_only_where_the_specular_share_matters():
    cam = PinholeCamera([0, -150, 250], [0, 40, 0], [0, 1, 0], 48, 36, 40)
    counts = []
    for rs in (0.3, 0.05):
        scene = wall_scene(Material([0.5] * 3, [rs] * 3, 20))
        ref = render_view(scene, cam, samples=512, seed=1)
        last = list(render_progressive(scene, cam, samples=32, max_samples=256, step=4, seed=2))[-1]
        floor = (ref.face >= 0) & (scene.face_material[np.maximum(ref.face, 0)] == 0)
        assert worst_block(last.total, ref.total, ref.hit) < 0.015
        counts.append((last.glossy_pixels, int(floor.sum())))
    (strong, n), (weak, _) = counts
    # Every floor pixel is glossy; the weaker the lobe, the fewer gather it per pixel.
    assert 0 < weak < strong < n and weak < 0.4 * n


def test_higher_orders_continue_on_a_low_discrepancy_sequence(monkeypatch):
    """The continuation directions of the 2nd and 3rd orders are stratified (R_d, one shift per receiver).

    Independent random numbers there left a receiver's higher orders with Monte Carlo noise several
    times the first order's (on its lattice); an interpolated cell of pixels shares that noise, which
    was the worst 5x5 block of the crevice (issue 15 item 2).
    """
    import reflectlab.core.render.render as render

    scene = crevice_scene()
    view = render_view(scene, CREVICE_CAM, bounces=0)
    sel = np.flatnonzero(view.hit.ravel())
    pts, nrm = view.points_mm.reshape(-1, 3)[sel], view.normals.reshape(-1, 3)[sel]
    gather = render._UnitGather(scene, 3, 1, None)

    def noise():
        a, _ = gather.gather(pts, nrm, 256, 1, 0)
        b, _ = gather.gather(pts, nrm, 256, 1, 1)
        return np.sqrt(((a - b).mean(axis=2) ** 2).mean(axis=0)) / a.mean(axis=(0, 2))

    stratified = noise()
    monkeypatch.setattr(render, "_path_points", lambda rng, recv, *rest: rng.random((2, recv.size)))
    independent = noise()
    # The first order is the same lattice either way; the higher orders' noise drops by ~1.5-1.7x.
    np.testing.assert_allclose(stratified[0], independent[0], rtol=1e-12)
    assert stratified[1] < 0.75 * independent[1]
    assert stratified[2] < 0.8 * independent[2]


def test_pixels_on_the_vertices_share_the_vertex_shadow_rays():
    """A SurfaceGrid naming each pixel's vertex: the direct light takes the vertex's light visibility."""
    scene = crevice_scene()
    vertices, normals = scene.vertices_mm, scene.vertex_normals
    mat = np.full(len(vertices), -1)
    mat[scene.faces[:, 0]] = scene.face_material
    grid = (1, len(vertices))
    own = SurfaceGrid(vertices.reshape(1, -1, 3), normals.reshape(1, -1, 3), mat.reshape(grid), CREVICE_CAM.eye_mm)
    shared = SurfaceGrid(vertices.reshape(1, -1, 3), normals.reshape(1, -1, 3), mat.reshape(grid), CREVICE_CAM.eye_mm,
                         np.arange(len(vertices)).reshape(grid))
    a = next(render_progressive_points(scene, own, bounces=0))
    rays_before = scene.caster.rays_cast
    b = next(render_progressive_points(scene, shared, bounces=0))
    # Some vertices face the light but lie in the wall's shadow: the test sees both cases.
    assert scene.vertex_light_visibility().min() == 0 and (a.direct > 0).any()
    np.testing.assert_array_equal(b.direct, a.direct)
    # One shadow ray per vertex (the visibility table), none of the direct light's own.
    assert scene.caster.rays_cast - rays_before == len(vertices)
    with pytest.raises(ReflectLabError, match="vertex that the render scene does not have"):
        next(render_progressive_points(scene, SurfaceGrid(own.points_mm, own.normals, own.material_index,
                                                          own.eye_mm, np.full(grid, len(vertices)))))
