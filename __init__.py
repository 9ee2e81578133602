"""ma2cl: representation pretraining for multi-agent reinforcement learning.

The repository root is this package. Its stage folders are subpackages:
``ma2cl.collect`` (environments, behaviour policies, collector), ``ma2cl.datasets`` (the on-disk
format, readers, samplers, exports), ``ma2cl.pretrain`` (encoders, objectives, probes) and
``ma2cl.finetune`` (online MAPPO / MAT). ``ma2cl.core`` holds what every job shares: configs,
run directories, the command line.
"""

__version__ = "0.1.0"
