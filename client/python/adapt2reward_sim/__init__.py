"""Simulated robot environments for evaluating adapt2reward reward models.

Subpackages:

- :mod:`adapt2reward_sim.metaworld`: the paper's seven MetaWorld tasks (DVD-style tabletop tasks
  rebuilt on MetaWorld 3.1.1 / MuJoCo 3.3.0) with scene variants, success criteria and scripted
  experts.

The simulator dependencies are not part of ``adapt2reward_client``; install them with
``pip install -r client/python/requirements-sim.txt``.
"""
