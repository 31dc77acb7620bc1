"""The paper's experiments and the studies beyond it: ``python -m experiments STUDY [options]``.

A repository tool, not part of the installed package: run it from a checkout's root (docs/reproduction.md).
It is four layers, each importing only those below it:

- :mod:`experiments.jobs`: job specs as data, the training and evaluation jobs, the local and Ray
  backends, the results folder, the YAML settings;
- :mod:`experiments.analysis`: pure pooling, comparisons across seeds, tables and the formatter;
- :mod:`experiments.figures`: figures from saved results only;
- :mod:`experiments.studies`: one :class:`~experiments.studies.study.Study` per file, and the one
  :func:`~experiments.studies.study.run` of their stages; :mod:`experiments.command` is their command line.
"""
