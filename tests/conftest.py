import os

# Nothing may be fetched from the Hub at test time; simulators render on the CPU.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("WANDB_MODE", "disabled")

import torch  # noqa: E402

# One intra-op thread for every test: the tensors are tiny, and on a busy 2-core machine a descheduled
# second OpenMP thread stalls every op (measured: 230 ms vs 4 ms for one MLP training step).
torch.set_num_threads(1)
