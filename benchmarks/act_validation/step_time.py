"""Time one training step (forward + backward + AdamW) of LeRobot ACT and act_histat on PickCube-shaped
state-only batches (state 16, env 10, action 7), batch 16, in-process, 1 thread."""
import sys, time, cProfile, pstats, io
import torch
torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 1)
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
import lerobot_histat  # noqa registers
from lerobot_histat.policies.act_histat import ACTHistatConfig, ACTHistatPolicy

FEAT_IN = {"observation.state": PolicyFeature(FeatureType.STATE, (16,)),
           "observation.environment_state": PolicyFeature(FeatureType.ENV, (10,))}
FEAT_OUT = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
B = 16

def make(kind, **kw):
    cls, pcls = (ACTConfig, ACTPolicy) if kind == "act" else (ACTHistatConfig, ACTHistatPolicy)
    cfg = cls(input_features=dict(FEAT_IN), output_features=dict(FEAT_OUT), device="cpu",
              pretrained_backbone_weights=None, **kw)
    return cfg, pcls(cfg)

def batch(cfg, kind):
    n = cfg.chunk_size * (2 if kind == "act_histat" else 1)
    return {"observation.state": torch.randn(B, 16), "observation.environment_state": torch.randn(B, 10),
            "action": torch.randn(B, n, 7), "action_is_pad": torch.zeros(B, n, dtype=torch.bool)}

def time_steps(kind, n=15, warm=3, prof=False, **kw):
    cfg, pol = make(kind, **kw)
    pol.train()
    if kind == 'act_histat':  # timestamps as the EpisodeTable gives them (profiled separately)
        pol._history_timestamps = lambda b_: torch.rand(B, cfg.chunk_size)
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-4)
    b = batch(cfg, kind)
    nparam = sum(p.numel() for p in pol.parameters())
    def step():
        loss, _ = pol.forward(dict(b))
        opt.zero_grad(); loss.backward(); opt.step()
    for _ in range(warm):
        step()
    if prof:
        pr = cProfile.Profile(); pr.enable()
    t = time.perf_counter()
    for _ in range(n):
        step()
    dt = (time.perf_counter() - t) / n
    if prof:
        pr.disable(); s = io.StringIO(); pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(25); print(s.getvalue())
    print(f"{kind:10s} {kw}: {dt*1000:7.1f} ms/step  ({nparam/1e6:.2f} M params)", flush=True)
    return dt

if __name__ == "__main__":
    mode = sys.argv[2] if len(sys.argv) > 2 else "grid"
    if mode == "grid":
        sized = dict(dim_model=256, dim_feedforward=1024)
        for kind in ("act", "act_histat"):
            time_steps(kind, chunk_size=30, n_action_steps=1, temporal_ensemble_coeff=0.01)  # suite cpu
            time_steps(kind, chunk_size=8, n_action_steps=1, temporal_ensemble_coeff=0.01)
            time_steps(kind, chunk_size=30, n_action_steps=1, temporal_ensemble_coeff=0.01, **sized)
            time_steps(kind, chunk_size=8, n_action_steps=1, temporal_ensemble_coeff=0.01, **sized)
    else:
        time_steps("act_histat", prof=True, chunk_size=30, n_action_steps=1, temporal_ensemble_coeff=0.01)
