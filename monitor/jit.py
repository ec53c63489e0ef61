"""The numeric core's compiler: numba ``njit`` kernels, cached on disk, free of the GIL.

A worker spends its time on one vehicle update after another, each a few dozen numpy calls
on arrays of a few dozen rows, where the calls cost more than the arithmetic. The hot
parts (``plugins.kinematics``, the state-aware candidates, ``kalman.arcs``, the envelope's
online check and normals, the whole streaming preprocessing, the window features, the SVM
decisions, the prediction message's numbers) are therefore plain loops compiled by numba. ``cache=True`` writes the
machine code beside each module (``__pycache__/*.nbi``, ``*.nbc``; numba falls back to a
per-user folder where that is not writable), so only the first process after an install
or a source change compiles (about 25 s here); ``monitor.pipeline.warm_up`` does that, or
loads the cache, before a service serves anyone. The cache is keyed on each module's source,
not on the options below: after changing them, delete ``__pycache__/*.nb[ic]``. ``nogil=True``
lets the UDP reader and MAVSDK's callback thread run while a kernel does (kept with the GIL, one
100-vehicle worker left 14–17 % of the updates queued upstream of its inboxes: README, Speed).
"""

from numba import njit

compiled = njit(cache=True, nogil=True)
