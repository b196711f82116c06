"""Reports: ``viscera reproduce``, the founding paper's experiments as an HTML page.

* :mod:`viscera.report.reproduce`: :func:`~viscera.report.reproduce.reproduce` runs the experiments
  (:class:`~viscera.report.reproduce.ReproduceConfig`) and writes ``report.html``, ``figures/*.png``
  and ``results.json`` (schema :data:`~viscera.report.reproduce.SCHEMA`);
* :mod:`viscera.report.figures`: one function per figure of the paper, on plain arrays;
* :mod:`viscera.report.html`: the self-contained page.

Import the submodules directly; this package imports nothing (matplotlib stays unloaded until a
figure is drawn).
"""

__all__: list[str] = []
