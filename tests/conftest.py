import os

import torch

# Small-tensor code runs fastest single-threaded, and CI machines are shared: avoid OpenMP oversubscription.
torch.set_num_threads(1)
os.environ.setdefault("MPLBACKEND", "Agg")
