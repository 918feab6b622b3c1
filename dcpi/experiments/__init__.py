"""Experiments as a library (issue #37): the Table V ablation's building blocks.

* :mod:`dcpi.experiments.runs`: model, data and trainer built from config files plus dotted
  overrides (``model.init_args.loss.cgdc=false``), the parser the CLI uses.
* :mod:`dcpi.experiments.records`: cache keys (a hash of a resolved config and the data's
  ``meta.json``), atomic records, wall-clock budgets.
* :mod:`dcpi.experiments.oracles`: the GT flow / GT pose in place of the FlowNet / PoseNet.
* :mod:`dcpi.experiments.diagnostics`: test-scene scores, the CPG-input diagnosis, schedules.
* :mod:`dcpi.experiments.curves`: learning curves with resumable checkpoints (Stage A).
* :mod:`dcpi.experiments.claims`: the paper's Table V claims judged by paired intervals.
* :mod:`dcpi.experiments.staged`: the staged protocol (Stage A, then Stage B per row) and the
  from-scratch one.
* :mod:`dcpi.experiments.bands`: a DepthNet's static-region error by GT depth band.
* :mod:`dcpi.experiments.steps`: one CPU training step and its networks-only floor (speed).

The scripts in ``benchmarks/`` are thin drivers of these modules.
"""
