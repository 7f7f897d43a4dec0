"""Suite-wide settings."""

import torch

# The tests' models are tiny: one intra-op thread is faster than two threads waiting on each
# other, and it makes the seeded, bit-for-bit comparisons independent of the machine's cores.
torch.set_num_threads(1)
