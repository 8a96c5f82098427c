"""FLOPs of one training step (forward + backward) per configuration, and where they go (load-independent)."""
import sys, time
import torch
from torch.utils.flop_counter import FlopCounterMode
sys.path.insert(0, __import__("os").path.dirname(__file__))
from step_time import make, batch, B
torch.set_num_threads(1)

def flops(kind, depth=False, **kw):
    cfg, pol = make(kind, **kw)
    pol.train()
    if kind == "act_histat":
        pol._history_timestamps = lambda b_: torch.rand(B, cfg.chunk_size)
    b = batch(cfg, kind)
    fc = FlopCounterMode(display=False, depth=3)
    with fc:
        loss, _ = pol.forward(dict(b)); loss.backward()
    t = time.perf_counter()
    for _ in range(3):
        loss, _ = pol.forward(dict(b)); loss.backward()
    dt = (time.perf_counter() - t) / 3
    tot = fc.get_total_flops()
    per = fc.get_flop_counts()
    top = {k: sum(v.values()) for k, v in per.items() if k.count(".") <= 2 and k != "Global"}
    top = sorted(top.items(), key=lambda kv: -kv[1])[:8]
    print(f"{kind:10s} {kw}: {tot/1e9:7.2f} GFLOP/step fwd+bwd, {dt*1000:.0f} ms (loaded machine); "
          + ", ".join(f"{k}={v/1e9:.2f}" for k, v in top), flush=True)

ens = dict(n_action_steps=1, temporal_ensemble_coeff=0.01)
small = dict(dim_model=256, dim_feedforward=1024)
for kind in ("act", "act_histat"):
    flops(kind, chunk_size=30, **ens)
    flops(kind, chunk_size=8, **ens, **small)
flops("act_histat", chunk_size=30, **ens, **small)
flops("act_histat", chunk_size=8, **ens)
