"""The seed paper's Table III alternatives to MPC, measured on our command model (issue 34).

- `dp_text`: differential privacy at inference: the UAV privatises its caption (CusText-style word mechanism,
  Laplace on numbers) before a server runs the plaintext model on it.
- `dp_sgd`: differential privacy in training: DP-SGD fine-tuning with Opacus (protects the fine-tune's rows).
- `federated`: FedAvg fine-tuning across UAV clients with non-IID data, aggregated by Flower's FedAvg strategy.
- `secure_row`: the MPC path's commands, latency and traffic, measured on the same captions.
- `finetune`: what the two training baselines share (rows to batches, per-example loss, saving a model).

The comparison harness that runs them all on the same captions is `scenarios.compare`.
"""
