import os

# Nothing may be fetched from the Hub at test time; simulators render on the CPU.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("WANDB_MODE", "disabled")

import torch  # noqa: E402

# One thread: tiny models run faster single-threaded, and CI's 2 cores are shared with subprocesses.
torch.set_num_threads(1)
