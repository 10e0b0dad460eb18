"""Federated learning: FedAvg fine-tuning of the command model across UAV clients with non-IID data.

Each UAV is a client that trains on its own missions and sends only weights; the server averages them with
Flower's FedAvg strategy (`flwr.server.strategy.FedAvg.aggregate_fit`, McMahan et al. 2017: the example-weighted
mean). Flower's simulation engine needs Ray (`flwr[simulation]` pins ray 2.55), which is too heavy for this 2-core
machine, so the rounds are driven here in one process: the server's parameters go to each client as Flower
`Parameters`, each client's update comes back as a Flower `FitRes`, and the strategy aggregates them. The bytes
per client are the serialized tensors of those messages, down and up.

Non-IID: a UAV's missions give it a role, and a role sees only some commands. `ROLES` splits the 12 command kinds
into 4 roles of 3 kinds each (label skew, the analogue of McMahan et al.'s two-class shards); client k holds the
rows whose expert command is of role k.

What it protects: the UAVs' training rows never leave them (the updates still carry information about them: no
DP, no secure aggregation here). What it does not: the weights are on every UAV, and inference runs onboard in
plaintext, so a captured UAV gives up the model (the captions stay on the UAV).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from command_model import DEFAULT_MODEL_DIR

ROLES: dict[str, tuple[str, ...]] = {
    "launch-recovery": ("takeoff", "land", "rth"),
    "transit": ("move", "reroute", "detour"),
    "survey": ("inspect", "orbit", "hold"),
    "formation-keeping": ("formation", "slow", "climb"),
}
"""Client k's command kinds (uav_node.language.commands' kinds); together they cover every kind once."""

ROUNDS = 4
LOCAL_STEPS = 12
"""Rounds x clients x local steps = 192 optimizer steps: what fits ~10 min of this 2-core machine (shared)."""
BATCH = 16
LEARNING_RATE = 1e-4
"""AdamW, fresh at each client each round (FedAvg's local solver); the rate of a fine-tune, as for DP-SGD."""


@dataclass
class FedConfig:
    rows: str  # JSONL of the clients' rows
    out: str
    exclude: list[str] = field(default_factory=list)  # JSONL files whose captions are dropped from `rows`
    init_from: str = str(DEFAULT_MODEL_DIR)
    rounds: int = ROUNDS
    local_steps: int = LOCAL_STEPS
    batch: int = BATCH
    lr: float = LEARNING_RATE
    limit: int | None = None
    max_minutes: float = 10.0
    seed: int = 0


def partition(rows: list[dict]) -> dict[str, list[dict]]:
    """Each role's rows (by the expert command's kind); a row of a kind no role has is an error."""
    role_of = {kind: role for role, kinds in ROLES.items() for kind in kinds}
    parts: dict[str, list[dict]] = {role: [] for role in ROLES}
    for r in rows:
        parts[role_of[r["command_json"]["kind"]]].append(r)
    return parts


def to_ndarrays(model) -> list[np.ndarray]:
    """The model's parameters (tied ones once), in named_parameters order: what travels each round."""
    return [p.detach().cpu().numpy().copy() for _, p in model.named_parameters()]


def load_ndarrays(model, arrays: list[np.ndarray]) -> None:
    with torch.no_grad():
        for (_, p), a in zip(model.named_parameters(), arrays, strict=True):
            p.copy_(torch.from_numpy(a))


def parameters_bytes(parameters) -> int:
    """Bytes of a Flower Parameters message's tensors (its payload on the wire)."""
    return sum(len(t) for t in parameters.tensors)


def local_fit(model, tokenizer, examples: list, steps: int, batch: int, lr: float, generator: torch.Generator
              ) -> None:
    """One client's local training from the current global weights (AdamW, shuffled batches)."""
    from command_model.baselines import finetune

    optim = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    model.train()
    for _ in range(steps):
        idx = torch.randint(len(examples), (batch,), generator=generator).tolist()
        loss = finetune.per_example_loss(model, finetune.batch(tokenizer, [examples[i] for i in idx])).mean()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()
        optim.zero_grad(set_to_none=True)


def train_federated(cfg: FedConfig) -> dict:
    """FedAvg rounds over the role clients; saves the global model to cfg.out and returns the training record."""
    from flwr.common import Code, FitRes, Status, ndarrays_to_parameters, parameters_to_ndarrays
    from flwr.server.strategy import FedAvg

    from command_model.baselines import finetune

    model, tokenizer = finetune.load_base(Path(cfg.init_from))
    rows, dropped = finetune.read_rows(Path(cfg.rows), cfg.exclude, cfg.limit)
    parts = partition(rows)
    clients = {role: finetune.encode(tokenizer, rows, model.config.n_positions) for role, rows in parts.items()}
    if any(not ex for ex in clients.values()):
        raise ValueError("every client needs rows: " + ", ".join(f"{k} {len(v)}" for k, v in clients.items()))
    strategy = FedAvg(fraction_fit=1.0, fraction_evaluate=0.0, min_fit_clients=len(clients),
                      min_available_clients=len(clients), accept_failures=False, inplace=False)
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    global_params = ndarrays_to_parameters(to_ndarrays(model))
    per_client = {role: {"down": 0, "up": 0} for role in clients}
    rounds, started, stop = [], time.monotonic(), "rounds done"
    for rnd in range(1, cfg.rounds + 1):
        if time.monotonic() - started > cfg.max_minutes * 60:
            stop = "time limit"
            break
        results, t0 = [], time.monotonic()
        for role, examples in clients.items():
            per_client[role]["down"] += parameters_bytes(global_params)
            load_ndarrays(model, parameters_to_ndarrays(global_params))
            local_fit(model, tokenizer, examples, cfg.local_steps, cfg.batch, cfg.lr, gen)
            res = FitRes(status=Status(code=Code.OK, message=""), parameters=ndarrays_to_parameters(
                to_ndarrays(model)), num_examples=len(examples), metrics={})
            per_client[role]["up"] += parameters_bytes(res.parameters)
            results.append((None, res))
        aggregated, _ = strategy.aggregate_fit(rnd, results, [])
        if aggregated is None:
            raise RuntimeError(f"FedAvg returned no parameters in round {rnd}")
        global_params = aggregated
        rounds.append({"round": rnd, "wall_s": round(time.monotonic() - t0, 1)})
    load_ndarrays(model, parameters_to_ndarrays(global_params))
    model.eval()
    import flwr

    record = {"method": f"FedAvg (flwr {flwr.__version__} FedAvg.aggregate_fit, rounds driven in-process)",
              "config": asdict(cfg), "clients": {role: len(ex) for role, ex in clients.items()},
              "dropped_as_evaluation_captions": dropped,
              "roles": {k: list(v) for k, v in ROLES.items()}, "rounds": len(rounds), "stop_reason": stop,
              "round_times": rounds, "bytes_per_client": per_client,
              "model_bytes": parameters_bytes(global_params),
              "wall_s": round(time.monotonic() - started, 1), "threads": torch.get_num_threads()}
    finetune.save(model, tokenizer, Path(cfg.out), record)
    return record
