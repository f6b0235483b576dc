"""Export writers that need more than core's dependencies (``reflectlab.exporters``).

Core describes every export format (``reflectlab.core.pipelines.export.FORMATS``)
but may not import VTK; the writers that need it live here and reach core only
through the entry-point group ``reflectlab.exporters`` declared in
``pyproject.toml`` (``reflectlab.core.io.export.registry``).  Core never imports
this package (an import-linter contract); this package imports core.

==============  ==============================================================
module          writes
==============  ==============================================================
``vtk_scene``   the surfaces in their materials under the calibrated light as
                a VTK scene (``--format vtk``; needs ``reflectlab[gui]``)
==============  ==============================================================
"""
