"""Tests of the fast view path (receiver_step / render_progressive) against analytic and per-pixel renders."""
import numpy as np
import pytest

from reflectlab.core.errors import Cancelled, ReflectLabError
from reflectlab.core.light_model import Attenuation
from reflectlab.core.material import Material
from reflectlab.core.progress import CancelToken
from reflectlab.core.render import PinholeCamera, RenderScene, render_progressive, render_view
from reflectlab.core.scene import rotation_from_normal, tessellate_box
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
