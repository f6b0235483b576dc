"""Exported materials re-rendered by VTK match ReflectLab's own direct render.

Scene: a 50 mm sphere (10242 vertices) 620 mm in front of E = [0, 0, 20], lit
from the paper's lamp position with a different attenuation per channel;
160 x 120 pixels, 12 degree field of view.  The reference is
``render_view(..., bounces=0)`` (eq. (1) with shadow rays, i.e.
``render_points`` with bounces=0 on the camera's first hits).  Compared on
the pixels that are at least 2 pixels inside the silhouette in both images
(the silhouette pixels are partly covered and VTK does not antialias them the
same way).  VTK's framebuffer is 8 bit, so 0.5/255 is the floor.

Measured (this machine, VTK 9.7, EGL):

=====================================  ===================  ===================
path                                   diffuse-only         Rs = 0.3, n = 100
=====================================  ===================  ===================
OBJ/MTL -> vtkOBJImporter (Phong)      max 0.7/255          max 0.85/255
our VTK scene (.vtp, n/4 Phong power)  max 0.7/255          max 0.85/255
glTF -> vtkGLTFImporter (PBR)          max 0.8/255          max 15/255, mean 1.3/255
=====================================  ===================  ===================

VTK's PBR path writes gamma-2.2 display values (decoded here with x^2.2),
divides the albedo by pi (so the lights get intensity pi, METHOD's point-light
irradiance pi L cos a) and reads KHR_materials_ior but not the colour of
KHR_materials_specular; in the highlight the GGX lobe of the stated roughness
differs from cos^n (narrower core, longer tails) and the Fresnel-weighted
diffuse is (1 - F) darker, hence the wider tolerance there.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import pyvista as pv  # noqa: E402
import vtk  # noqa: E402
from scipy.ndimage import binary_erosion  # noqa: E402

from reflectlab.core.io.export.gltf import write_glb  # noqa: E402
from reflectlab.core.io.export.mesh import ExportMesh, preview_sphere  # noqa: E402
from reflectlab.core.io.export.obj_mtl import write_obj  # noqa: E402
from reflectlab.core.model.light_model import Attenuation, Light  # noqa: E402
from reflectlab.core.model.material import Material  # noqa: E402
from reflectlab.core.render.render import PinholeCamera, RenderScene, render_view  # noqa: E402
from reflectlab.exporters import vtk_scene  # noqa: E402

W, H, FOV = 160, 120, 12.0
CAM = {"eye_mm": [0.0, 0.0, 20.0], "look_at_mm": [0.0, 0.0, -600.0], "up": [0.0, 1.0, 0.0], "fov_y_deg": FOV}
LIGHT = Light(np.array([-131.8, -41.4, -112.8]), None,
              Attenuation([4e-6, 4.5e-6, 5e-6], [1e-4, 1e-4, 1e-4], [0.2, 0.2, 0.2]))
DIFFUSE = Material([0.6, 0.4, 0.3], [0.0, 0.0, 0.0], 100, "matte")
GLOSSY = Material([0.6, 0.4, 0.3], [0.3, 0.3, 0.3], 100, "glossy")
COLOURED = Material([0.6, 0.4, 0.3], [0.3, 0.25, 0.15], 100, "coloured")


@pytest.fixture(autouse=True)
def _off_screen():
    # Set for these tests only: a process-wide pv.OFF_SCREEN (e.g. at import,
    # i.e. during collection) leaves every later QtInteractor without an
    # interactor and broke the GUI tests of a full run.
    old = pv.OFF_SCREEN
    pv.OFF_SCREEN = True
    yield
    pv.OFF_SCREEN = old


@pytest.fixture(scope="module")
def mesh():
    return preview_sphere(subdivisions=5)


def _reference(mesh, material):
    scene = RenderScene(mesh.vertices_mm, mesh.faces, mesh.normals, np.zeros(len(mesh.faces), int), [material],
                        LIGHT.position_mm, LIGHT.attenuation)
    cam = PinholeCamera(np.array(CAM["eye_mm"]), np.array(CAM["look_at_mm"]), np.array(CAM["up"]), W, H, FOV)
    view = render_view(scene, cam, bounces=0)
    return view.total, view.hit


def _imported_property(importer):
    importer.Update()
    actors = importer.GetRenderer().GetActors()
    actors.InitTraversal()
    actor = actors.GetNextActor()
    assert actor is not None, "the VTK importer produced no actor"
    return actor


def _imported_mesh(actor, scale):
    """The importer's own geometry (scaled to mm) as an ExportMesh."""
    from vtk.util.numpy_support import vtk_to_numpy

    from reflectlab.core.io.export.mesh import ExportMesh

    actor.GetMapper().Update()
    poly = actor.GetMapper().GetInput()
    pts = vtk_to_numpy(poly.GetPoints().GetData()).astype(float) * scale
    normals = vtk_to_numpy(poly.GetPointData().GetNormals()).astype(float)
    cells = vtk_to_numpy(poly.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    return ExportMesh(pts, cells, normals)


def _compare(img, ref, hit):
    inner = binary_erosion(hit, iterations=2) & binary_erosion(img.sum(axis=2) > 0, iterations=2)
    assert inner.sum() > 5000
    d = np.abs(img - ref)[inner]
    print(f"VTK vs direct render: max {d.max() * 255:.2f}/255, mean {d.mean() * 255:.2f}/255 over {inner.sum()} px")
    return d.max() * 255, d.mean() * 255


def _render(mesh, material, prop=None, intensity=1.0, scale=1.0):
    p = vtk_scene.build_plotter(LIGHT, material, mesh, window_size=(W, H), camera=CAM, actor_property=prop)
    for lt in p.renderer.lights:
        lt.intensity = intensity
    img = vtk_scene.render_linear(p)
    p.close()
    return img


@pytest.mark.parametrize("material, tol_max", [(DIFFUSE, 2.0), (GLOSSY, 2.0), (COLOURED, 2.0)])
def test_obj_mtl_rendered_by_vtk_matches_direct_render(tmp_path, mesh, material, tol_max):
    obj, mtl = write_obj(tmp_path / "m.obj", mesh, material, with_colors=False)
    imp = vtk.vtkOBJImporter()
    imp.SetFileName(str(obj))
    imp.SetFileNameMTL(str(mtl))
    prop = _imported_property(imp).GetProperty()
    # vtkOBJImporter (VTK 9.7) builds the material but an actor without faces from
    # 'f a//a' lines; the geometry comes through VTK's OBJ reader instead.
    reader = vtk.vtkOBJReader()
    reader.SetFileName(str(obj))
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputConnection(reader.GetOutputPort())
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    vmesh = _imported_mesh(actor, 1.0)
    assert np.allclose(vmesh.vertices_mm, mesh.vertices_mm, atol=1e-4)
    # VTK's OBJ importer reads Ns as a Phong power Ns / 4: the same equivalence as our scene.
    assert prop.GetSpecularPower() == pytest.approx(material.n / 4)
    assert prop.GetDiffuseColor() == pytest.approx(tuple(material.Rd))
    prop.SetInterpolationToPhong()
    ref, hit = _reference(mesh, material)
    worst, mean = _compare(_render(vmesh, material, prop), ref, hit)
    assert worst <= tol_max and mean <= 0.5


@pytest.mark.parametrize("material, tol_max, tol_mean", [(DIFFUSE, 2.0, 0.6), (GLOSSY, 20.0, 2.5)])
def test_gltf_rendered_by_vtk_pbr_matches_direct_render(tmp_path, mesh, material, tol_max, tol_mean):
    path = write_glb(tmp_path / "m.glb", material, mesh)
    imp = vtk.vtkGLTFImporter()
    imp.SetFileName(str(path))
    actor = _imported_property(imp)
    prop = actor.GetProperty()
    assert prop.GetInterpolationAsString() == "Physically based rendering"
    assert prop.GetRoughness() == pytest.approx((2 / (material.n + 2)) ** 0.25, rel=1e-6)
    # The glb holds metres; the lights are in mm.
    vmesh = _imported_mesh(actor, 1000.0)
    assert np.allclose(vmesh.vertices_mm, mesh.vertices_mm, atol=1e-3)
    img = _render(vmesh, material, prop, intensity=math.pi) ** 2.2
    ref, hit = _reference(mesh, material)
    worst, mean = _compare(img, ref, hit)
    assert worst <= tol_max and mean <= tol_mean
    if material is GLOSSY:
        assert img.max() == pytest.approx(ref.max(), rel=0.03)


def test_vtk_scene_file_round_trip_reproduces_the_direct_render(tmp_path, mesh):
    path = vtk_scene.write_scene(tmp_path / "scene.vtp", LIGHT, COLOURED, mesh)
    plotter, light, material, back = vtk_scene.load_scene(path, window_size=(W, H), camera=CAM)
    assert np.array_equal(light.attenuation.kq, LIGHT.attenuation.kq) and material.n == COLOURED.n
    lights = plotter.renderer.lights
    assert len(lights) == 3
    for k, lt in enumerate(lights):
        assert lt.positional and lt.cone_angle == 180.0
        assert tuple(lt.diffuse_color)[:3] == tuple(np.eye(3)[k])
        assert lt.attenuation_values == pytest.approx((LIGHT.attenuation.kc[k], LIGHT.attenuation.kl[k],
                                                       LIGHT.attenuation.kq[k]))
    img = vtk_scene.render_linear(plotter)
    plotter.close()
    ref, hit = _reference(back, COLOURED)
    worst, mean = _compare(img, ref, hit)
    assert worst <= 2.0 and mean <= 0.5


def test_vtk_scene_refuses_another_suffix(tmp_path, mesh):
    from reflectlab.core.errors import FormatError

    with pytest.raises(FormatError, match=r"SCENE\.vtp .*or SCENE\.vtk"):
        vtk_scene.write_scene(tmp_path / "scene.obj", LIGHT, DIFFUSE, mesh)


@pytest.mark.parametrize("suffix", [".vtp", ".vtk"])
def test_vtk_scene_of_several_parts_round_trips(tmp_path, mesh, suffix):
    """Two surfaces in two materials: each triangle keeps its material, in XML and in legacy files."""
    shifted = ExportMesh(mesh.vertices_mm + [150.0, 0.0, 0.0], mesh.faces[:100], mesh.normals)
    path = vtk_scene.write_scene_parts(tmp_path / f"two{suffix}", LIGHT, [(DIFFUSE, mesh), (COLOURED, shifted)])
    light, parts = vtk_scene.load_scene_parts(path)
    assert np.allclose(light.position_mm, LIGHT.position_mm)
    assert [len(m.faces) for _, m in parts] == [len(mesh.faces), 100]
    assert np.allclose(parts[0][0].Rd, DIFFUSE.Rd) and np.allclose(parts[1][0].Rs, COLOURED.Rs)
    assert np.allclose(parts[1][1].vertices_mm[:, 0].min(), shifted.vertices_mm[np.unique(shifted.faces), 0].min())
