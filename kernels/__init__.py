"""The pipeline stages of shapematch-warp (installed as ``shapematch_warp.kernels``).

Each stage module holds its Warp kernels and the host function that launches
them on one shard of objects, ``stage(model, state, contacts, data, shard)``
(``shapematch_warp.solver`` calls them in order):

- ``shape_match``: the fused substep per object (sums, fit, goals, vertex
  update), built from ``goal_map`` (the fit per model), ``polar``,
  ``volume``, ``quadratic`` and ``static_contact`` (ground and colliders);
- ``project``: the prediction and the final velocity of a collision substep;
- ``collide``: object-object contacts (broad phase, pairs, impulses);
- ``sleep``: still objects fall asleep, moving ones wake their neighbours.

``sdf`` builds and samples signed distance grids, ``rigid`` an object's rigid
motion, ``stream`` is the benchmark's memory floor, ``types`` the precisions.
"""
