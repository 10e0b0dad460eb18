"""`privswarm compare`: the seed paper's Table III measured: plaintext, DP at inference, DP-SGD, FedAvg and MPC on
the same test captions in one run (harness), its table (table) and its plot (plot)."""
