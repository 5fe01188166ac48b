# %% [markdown]
# # 4. Training with the library's own loop
# **What this shows:** a short run of the tiny preset on synthetic homography pairs with
# `adamatcher_jax.training.loop.train` (the function behind `train.py`): the loss curve, a
# checkpoint written by orbax, and training resumed from it (model, optimizer, step and data
# stream restored exactly). Real training runs much longer (`configs/synthetic_tiny.json`).

# %%
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path.cwd()))
sys.path.insert(0, str(Path.cwd() / "notebooks"))
import numpy as np
from _common import DATA, REPO, show

from adamatcher_jax.training.checkpoint import Checkpointer
from adamatcher_jax.training.loop import train
from adamatcher_jax.training.run_config import load_config
from adamatcher_jax.viz import line_plot

run = Path(tempfile.mkdtemp(prefix="adamatcher_nb_"))
cfg = load_config(REPO / "configs" / "tiny_smoke.json", [f'data.images=["{DATA / "natural"}"]', "train.steps=3"])
print(json.dumps(cfg.to_dict()["train"], indent=1))

# %%
summary = train(cfg, run, progress=False, stop_after=2)  # stop after 2 steps, as if interrupted
print("checkpoints:", Checkpointer(run / "checkpoints").all_steps())
summary = train(cfg, run, progress=False)  # resumes at step 2 and finishes
print("finished at step", summary["step"], "->", summary["weights"])

# %%
rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if '"loss"' in x]
steps = [r["step"] for r in rows]
show(
    line_plot(
        {
            "total": (steps, [r["loss"] for r in rows]),
            "L_M": (steps, [r["matching"] for r in rows]),
            "L_cas": (steps, [r["cas"] for r in rows]),
        },
        xlabel="step",
        ylabel="loss",
    ),
    "training_curve.png",
)
assert steps == [1, 2, 3]

# %% [markdown]
# The exported `model.npz` carries its config and loads like any weights file:

# %%
import adamatcher_jax as am

model = am.load_official(run / "model.npz")
print(
    model.cfg.block_dims,
    "->",
    am.Matcher(model).match(np.zeros((64, 64, 3), np.uint8) + 128, np.zeros((64, 64, 3), np.uint8) + 128, resize=None).keypoints0.shape,
)
