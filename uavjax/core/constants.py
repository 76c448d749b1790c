"""Sensor models: two IMUs, magnetometer, barometer, GPS with multipath, laser range.

Every function here is a pure single-world JAX function (``vmap`` over worlds;
a sweep over noise settings is a ``vmap`` over a batched :class:`SensorsConfig`).

Frames and conventions: world ``w`` is z-up (MuJoCo), body ``b`` is x forward,
y left, z up; quaternions are MuJoCo's ``(w, x, y, z)``, body-to-world, so
``v_w = R(q) @ v_b``. Both IMUs' axes are aligned with the body axes; only
their mount points (lever arms from the centre of mass) differ.

Multi-rate: the simulation calls :func:`sensors_step` once per control tick
(period ``dt``). The IMUs and the magnetometer (when its rate is not lower) are
sampled every call; slower sensors are flagged by ``*_due`` booleans in
:class:`Readings` computed from the tick counter and their static rates. Every
reading is computed every tick (it is cheap, and under ``vmap`` a branch would
cost as much); the consumer (the estimator) uses a reading only where its
``due`` flag is set.
"""

from __future__ import annotations

GRAVITY_MPS2 = 9.80665
