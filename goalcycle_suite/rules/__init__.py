"""The game's pure rules, below everything that builds or plays a world.

  game       the cyclic-order reward rule (orders, reversals, scoring a goal entry)
  topology   crossing counts and sampling an order's topology
  geometry   the planar geometry of goals and paths (numba kernels)
  dropout    the expert-dropout schedules

No MuJoCo and no I/O: arenas (goalcycle_suite.arenas), bots (goalcycle_suite.bots) and the
task (goalcycle_suite.tasks) import these, never the other way round.
"""
