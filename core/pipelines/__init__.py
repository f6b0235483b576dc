"""Whole procedures a lab runs, as plain functions the CLI and the workstation both call.

==============  ==============================================================
module          procedure
==============  ==============================================================
``export``      the materials of one or several regions (with their surfaces, the
                light) in other tools' formats, each format's meaning and limits
==============  ==============================================================

Qt-free, like the rest of ``core``; long work takes ``progress=`` and ``cancel=``.
"""
