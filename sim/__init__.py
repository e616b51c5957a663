"""The simulated tasks, and nothing of learning: each a finite set of states and actions with its
true transitions, a renderer of noisy observations and a Gymnasium environment.

- :mod:`sim.task`: the :class:`~sim.task.Task` interface every task implements and
  :func:`~sim.task.get_task`, the registry that builds one from its config. Code outside sim/
  imports this module only: it asks the interface, never which task it has.
- :mod:`sim.box`: box stacking, the paper's Table I (pymunk physics, a numpy renderer).
- :mod:`sim.folding`: T-shirt folding, the paper's Sec. VI (geometric cloth folding with shapely).
- :mod:`sim.toy`: a token on a ring of cells, for tests whose plans succeed in seconds.
- :mod:`sim.lighting`: the random lighting both image renderers share.
"""
