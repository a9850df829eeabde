"""The application around the library: files, folders, reports, export, render and the CLI.

Everything here is host I/O: the experiment and sweep TOML readers (``_config``, ``_sweep``),
output folders (``_outdir``), ``summary.json`` and plots (``_report``), KUKA KRL export
(``_export``), MuJoCo rendering (``_render``), mesh/CSV contours (``_part``), the compile
cache and its warm-up (``_cache``, ``_warmup``), ``--profile`` (``_profile``), ``--reference``
(``_reference_engine``) and the ``jaxseq`` command (``cli``).  None of it is traced by JAX.
The library one level up never imports this package (``tests/test_api.py`` checks it); what
a researcher calls from Python is re-exported by ``jaxseq`` itself.
"""
