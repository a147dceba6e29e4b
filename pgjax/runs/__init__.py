"""The run layer: training runs that are never lost, above the algorithm layer.

- :mod:`~pgjax.runs.registry`: every training loop by name, its config and what it acts in;
- :mod:`~pgjax.runs.checkpoint`: checksummed, atomic checkpoints and exact resumption
  (``train_resumable``) around any :class:`~pgjax.algos.trainer.Trainer`;
- :mod:`~pgjax.runs.progress`: progress reports from inside the compiled loop;
- :mod:`~pgjax.runs.sharding`: seeds over the devices of one host or many (a mesh), and
  the results gathered back;
- :mod:`~pgjax.runs.sweep`: a grid of configs × seeds in as few compiled programs as it
  takes;
- :mod:`~pgjax.runs.store`: a run's folder (``run.json``, ``policy.msgpack``,
  ``checkpoints/``) and :func:`~pgjax.runs.store.load` of the policy it leaves behind.

Layers import downward only: estimators ← envs ← algos ← runs ← variance, CLI.
"""

from pgjax.runs import checkpoint, progress, registry, sharding, store, sweep

__all__ = ["checkpoint", "progress", "registry", "sharding", "store", "sweep"]
