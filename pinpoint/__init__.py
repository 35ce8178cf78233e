"""Pinpoint, the application: the ``pinpoint`` command line, the study's pipeline stages,
typed settings and presets, the report and its figures.

The mathematics lives in the domain packages below it (``landers``, ``controllers``,
``certification``); this package only wires their functions together.
"""
