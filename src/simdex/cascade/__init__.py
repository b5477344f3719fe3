"""The mining cascade (SiMDex §3.2): one module per stage, then the run that strings them together.

Stages (each imports only the layers below it: ``layout``, ``store``, ``embed``, ``io``, never
:mod:`simdex.cascade.mine`, :mod:`simdex.cascade.run` or :mod:`simdex.engines`):

- :mod:`simdex.cascade.pose_index`: IVF lists of fingertip states, exact within the probed lists;
- :mod:`simdex.cascade.recall`: Stage I, pose neighbours and instruction similarity fused by rank;
- :mod:`simdex.cascade.ranking`: Stage II, motion components of the future window, summed ranks;
- :mod:`simdex.cascade.flow`: Stage III's signal, clip-level optical-flow descriptors, their cache;
- :mod:`simdex.cascade.rerank`: Stage III inside a run (descriptors of anchors and candidates).

The run layer:

- :mod:`simdex.cascade.mine`: anchors → recall → ranking → re-ranking → run directory
  (``simdex.mine``);
- :mod:`simdex.cascade.mine_ray`: the same run with the pool sharded over Ray actors;
- :mod:`simdex.cascade.run`: a finished run's tables (``simdex.Run``).
"""
