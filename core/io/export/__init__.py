"""Exporters: fitted materials, the light, meshes and measurement reports in users' formats.

==============  ==============================================================
module          writes
==============  ==============================================================
``pbr``         the Rd, Rs, n -> base colour / roughness / F0 / IOR conversion
``mesh``        the exported surface (scan region or preview sphere)
``obj_mtl``     Wavefront OBJ + MTL (Kd, Ks, Ns, illum 2), full precision
``gltf``        glTF 2.0 .glb with KHR_materials_specular and KHR_materials_ior
``materialx``   MaterialX standard_surface
``usd``         USD Preview Surface (.usda text)
``light``       light position and per-channel attenuation (JSON)
``report``      measurement report: one HTML page, a PDF, JSON, class CSV (``write_report``)
``report_*``    its figures (matplotlib, Agg), HTML page and PDF pages
``provenance``  input SHA-256, software versions, the invocation
``registry``    the writers of formats core cannot write itself (the VTK scene),
                found by name through the entry-point group ``reflectlab.exporters``
==============  ==============================================================

The VTK/pyvista scene's writer is outside core (core does not import VTK); ``registry``
finds it through the package metadata.
"""
