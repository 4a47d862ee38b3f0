"""The fleet simulator in the MARL ecosystem: the PettingZoo env's helpers, a batched TorchRL env, BenchMARL tasks.

`learners` (learner slots and the copy seed, shared by both wrappers) and `render` (the top view) need only
numpy, torch and matplotlib; `torchrl_env` needs the `ecosystem` extra (torchrl, tensordict), `benchmarl_task`
and `baseline` need BenchMARL too (`pip install 'marlcc[train,ecosystem]'`).
"""
