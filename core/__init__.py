"""ReflectLab measurement core: everything a script or batch run can do.

Pure numpy / scipy / trimesh / embreex / pyserial code; no Qt and no VTK (a
test enforces this).  One module per step of the method in
``shared/paper/METHOD.md``:

========================  ==============================================================
module                    holds
========================  ==============================================================
``scan``, ``scan_io``     the digitizer scan and its on-disk folder format
``grid_mesh``             triangle mesh and robust normals from the range grid
``phong``                 the reflection model, eq. (1), and its angles
``light_model``           light position + attenuation L(r) (``light.json``)
``material``              Rd, Rs, n of one uniform region (``material.json``)
``cylinder_fit``          cylinder fit to a region of range points
``highlight_streak``      detection of the highlight streak on a cylinder
``light_position``        METHOD §3: the three-plane construction and beyond
``light_color``           METHOD §4: kq, kl, kc from white-plate scans
``separation``            METHOD §5.1: region geometry, classes, interreflection detection
``reflectance``           METHOD §5.2-5.4: Rd, n, Rs (paper and default estimators)
``raycast``, ``render``   METHOD §6: rendering with interreflection
``scene``, ``synth``      the virtual lab and its digitizer synthesiser
``digitizer``             the serial link: protocol, driver, virtual digitizer
``demo``                  the whole method on the virtual lab, beside the truth
``cli``                   the headless ``reflectlab`` command
========================  ==============================================================

Long operations take ``progress`` (a callable ``progress(fraction, message)``)
and ``cancel`` (a :class:`~reflectlab.core.progress.CancelToken`).
"""

__version__ = "0.1.0"
