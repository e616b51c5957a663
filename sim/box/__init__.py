"""The simulated box-stacking task of the paper's Table I (docs/simulator.md).

- :mod:`sim.box.state`: the symbolic task: 288 states of 4 boxes in a 3x3 grid, 48 actions, validity.
- :mod:`sim.box.world`: the pymunk world: drop boxes with random offsets, settle, detect failures.
- :mod:`sim.box.render`: the headless numpy renderer (wall, table, box materials, shadows, noise).
- :mod:`sim.box.scene`: one observation of a state: settle (with re-drops), then render.
- :mod:`sim.box.env`: :class:`~sim.box.env.BoxStackEnv`, its Gymnasium environment.
- :mod:`sim.box.task`: :class:`~sim.box.task.BoxStackingTask`, the task behind :class:`sim.task.Task`.
"""
