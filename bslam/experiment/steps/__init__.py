"""The work of each experiment stage, one module per stage (the declarations are in
:mod:`bslam.experiment.stage_table`, the driver in :mod:`bslam.experiment.runner`).

Each module holds functions that take their inputs as arguments (config sections, trajectories, fixes, paths)
and a ``run_*(ctx)`` entry the stage table names: it reads the stage's inputs from the run folder through a
:class:`bslam.experiment.context.RunContext`, calls them and writes the stage's outputs. A stage's module is
part of its code (:func:`bslam.digest.code_fingerprint` follows its imports), so this ``__init__`` imports none
of them: a change to one stage's module reruns that stage and its dependants, not every stage.
"""
