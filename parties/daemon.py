"""The party daemon: one MPC party serving client requests over Zenoh until stopped.

Flow of a request (all keys under privswarm/<deployment>/):
  client  --req/<client>/<request id>/<party>-->  each party (its own part only)
  party   --ctl/<party>/0: have(request id, public digest)-->  leader (party 0)
  leader  --ctl/0/<party>: run(batch, MPC session id)-->  parties 1 and 2
  parties run the named program in one MPC session (engine over ZenohTransport)
  party   --res/<client>/<request id>/<party>-->  client (its re-randomised component)
  or      --err/<client>/<request id>/<party>-->  client (a reason; never a secret)
The schedule depends only on public metadata (protocol.net.messages.RequestHeader's
public digest).  Bad requests are rejected with a logged reason and the daemon
keeps serving; a failed MPC session (timeout, lost peer) fails its batch only.
Who may call what: the client of a request is its key's client chunk, which the access
control (protocol.net.zenoh_acl) lets only that UAV's certificate put on, so it is
authenticated; every client is a UAV identity (the PKI issues no other client
certificates) and may run only the programs that declare UAV callers (command.generate, gpt2.generate),
the engine's ops.* only with `serve_ops_to_uavs` (parties.programs.authorize).  Before a
request is decoded its size is checked against the largest legitimate request of this
daemon (`_request_limit`) and its client's requests in flight against
`max_pending_per_client`; both refusals are sent to the client at once.
When a link it dials (to a party j < its own index) comes up, a party echoes over it
(ctl/<party>/<j>: ping(nonce), answered by pong(nonce)) and reopens its zenoh session
if no echo returns (parties.link_check says why).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from parties import generation
from parties.link_check import LinkChecker
from parties.programs import BENCHMARK, REGISTRY, UAV, ProgramError, authorize, elements, lookup
from parties.schedule import DEFAULT_ARRIVAL_DEADLINE_S, Scheduler
from protocol.mpc import io, native
from protocol.mpc.errors import FrameError, ProtocolError
from protocol.mpc.party import new_session_id
from protocol.net import messages
from protocol.net.keys import KeySpace
from protocol.pki.deployment import PARTY_ROLES, load_deployment, uav_name

log = logging.getLogger("privswarm.party")

LEADER = 0
SEEN_REQUEST_MEMORY = 100_000
"""How many recent request ids a party remembers to refuse replays."""
TICK_S = 0.05
"""Leader's scheduling period when idle (requests are scheduled as soon as they are ready)."""
RELINK_MIN_INTERVAL_S = 10.0
RELINK_MAX_INTERVAL_S = 300.0
"""Reopens of the zenoh session after failed link checks are this far apart at least (doubling while
they keep failing, up to the maximum), so a peer that never echoes cannot keep this party relinking."""
RELINK_OPEN_ATTEMPTS = 10
"""Tries (1 s apart) to open the new zenoh session of a relink before the error propagates."""
REQUEST_LINK_SLACK = 4
"""The parties' zenoh links drop (low_pass_filter, protocol.net.zenoh_config) a request message longer than this
many times the daemon's own request limit before it reaches the daemon; one between the two bounds reaches the
daemon, which refuses it before decoding with an error to its client."""


MAX_EVENTS_BEFORE_SCHEDULING = 256
"""The leader schedules once its queue of reports is empty, or after this many (a bound: it cannot be starved)."""


class DaemonConfig(BaseModel):
    """A party daemon's settings (config file, JSON; command-line flags override)."""

    model_config = ConfigDict(extra="forbid")
    deployment: Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9-]{0,62}$")] = "default"
    party: Annotated[int, Field(ge=0, le=2)]
    addresses: Annotated[list[str], Field(min_length=3, max_length=3)] = Field(
        description="host:port each party listens on, in party order")
    bind: str | None = Field(None, description="listen address if not this party's entry in addresses")
    keys_dir: Path | None = Field(None, description="deployment key directory from `privswarm keys init`")
    insecure: bool = Field(False, description="plain TCP without TLS or access control (tests only)")
    uavs: list[str] | None = Field(None, description="UAV roles allowed to submit (default: from keys_dir)")
    op_timeout_s: Annotated[float, Field(gt=0, le=3600)] = Field(
        30.0, description="seconds to wait for a peer; party clocks must agree to well within this (run orders "
        "older than it are skipped)")
    max_batch: Annotated[int, Field(ge=1, le=256)] = 8
    arrival_deadline_s: Annotated[float, Field(gt=0, le=3600)] = DEFAULT_ARRIVAL_DEADLINE_S
    batch_window_s: Annotated[float, Field(ge=0, le=10)] = Field(
        0.0, description="at most how long the leader holds a ready request for others to join its batch; a batch "
        "starts sooner, with no idle wait, once every client of the previous batch has asked again "
        "(parties.schedule)")
    model_shares: Path | None = Field(None, description="share directory from `privswarm model share` (serves "
                                      "command.generate for a lean command model, gpt2.generate for a GPT-2)")
    model_hash: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] | None = Field(
        None, description="refuse to start unless the shared model has this hash")
    serve_ops_to_uavs: bool = Field(
        False, description="serve the engine's ops.* programs to UAV identities: benchmarks and tests only (an op "
        "on a large input makes the parties send far more than the request); otherwise a UAV may call only "
        "the model programs")
    reveal_command_length: bool = Field(
        False, description="let gpt2.generate requests stop at an end token (eos_id): every party then learns each "
        "command's length in tokens, which names the command (docs/security.md). Benchmarks only; a lean command "
        "model always runs its fixed pass")
    max_pending_per_client: Annotated[int, Field(ge=1, le=4096)] = Field(
        4, description="requests one client may have waiting at this party; more are refused at once")
    max_ops_input_elements: Annotated[int, Field(ge=1, le=messages.MAX_INPUT_ELEMENTS)] = Field(
        1 << 17, description="most input elements (and output elements) of one ops.* request, with "
        "serve_ops_to_uavs; larger ones are refused at once")


def load_config(path: Path | None, overrides: dict[str, Any]) -> DaemonConfig:
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read config file {path}: {exc}") from None
        if not isinstance(data, dict):
            raise ValueError(f"config file {path} must hold a JSON object")
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return DaemonConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ValueError(f"invalid config: {'.'.join(map(str, first['loc']))}: {first['msg']}") from None


class Control(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["have", "run", "reject"]
    request_ids: Annotated[list[Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")]], Field(max_length=256)]
    digest: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] | None = None
    session_id: Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")] | None = None
    reason: Annotated[str, Field(max_length=500)] | None = None
    issued_at: float | None = None  # leader's wall clock when it issued a run order


def _kv(**fields: Any) -> str:
    return " ".join(f"{k}={v}" for k, v in fields.items())


class PartyDaemon:
    """One party's long-running service; `serve()` blocks until `stop()`."""

    def __init__(self, config: DaemonConfig) -> None:
        self.config = config
        self.index = config.party
        self.role = PARTY_ROLES[config.party]
        self.keys = KeySpace(config.deployment)
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._pending: dict[str, tuple[messages.RequestHeader, list[io.ClientInput]]] = {}
        self._seen: OrderedDict[str, None] = OrderedDict()
        self._scheduler = (Scheduler(config.max_batch, config.arrival_deadline_s, config.batch_window_s)
                           if self.index == LEADER else None)
        self._entities: list[Any] = []
        self._ctl_pubs: dict[int, Any] = {}
        self._to_leader: list[tuple[float, Control]] = []
        """'have' reports not yet delivered: held while the leader's subscriber is not matched."""
        self.session: Any = None
        self.presence: Any = None
        self._zenoh_settings: Any = None
        self._links = LinkChecker(self._send_ctl, self._ctl_ready)
        self._relink_interval_s = RELINK_MIN_INTERVAL_S
        self._last_relink = -float("inf")
        self.served = 0
        self.model: generation.LoadedModel | None = None
        self._callers = {UAV} | ({BENCHMARK} if config.serve_ops_to_uavs else set())
        self._max_request_bytes = self._request_limit()

    def _request_limit(self) -> int:
        """Bytes of the largest legitimate request to this party: a gpt2.generate prompt of the served model's
        every position (bit-packed one-hot, as the UAV client sends it) and, with serve_ops_to_uavs, an op on
        max_ops_input_elements ring elements, each with its headers (protocol.net.messages.request_bytes_bound)."""
        bounds = [messages.request_bytes_bound([])]
        if self.model is not None:
            s = self.model.shape
            bounds.append(messages.request_bytes_bound([messages.bits_bytes((1, s.n_positions, s.vocab_size))]))
        if self.config.serve_ops_to_uavs:
            arity = max(len(p.inputs) for p in REGISTRY.values() if BENCHMARK in p.callers)
            payload = messages.RING_ELEMENT_BYTES * self.config.max_ops_input_elements
            bounds.append(messages.request_bytes_bound([payload] + [0] * (arity - 1)))
        return max(bounds)

    # -- set-up -------------------------------------------------------------------
    def _uav_roles(self) -> list[str]:
        if self.config.uavs is not None:
            return list(self.config.uavs)
        if self.config.keys_dir is not None:
            return list(load_deployment(self.config.keys_dir, role=self.role).uav_roles)
        return [uav_name(i) for i in range(16)]

    def start(self) -> None:
        from protocol.net import zenoh_config as zc
        from protocol.net.zenoh_acl import party_acl

        cfg = self.config
        if cfg.model_shares is not None:
            self.model = generation.LoadedModel.load(cfg.model_shares, self.index, cfg.model_hash,
                                                     cfg.reveal_command_length)
            s = self.model.shape
            log.info(_kv(event="model_loaded", model=self.model.manifest.model_hash[:16], layers=s.n_layer,
                         width=s.n_embd, vocab=s.vocab_size))
        self._max_request_bytes = self._request_limit()
        tls, acl = None, None
        if not cfg.insecure:
            if cfg.keys_dir is None:
                raise ValueError("keys_dir is required unless --insecure is given")
            keys = load_deployment(cfg.keys_dir, role=self.role)  # its own entry is all a party needs
            tls = zc.TlsFiles.single(keys.ca_cert, keys.cert_path(self.role), keys.key_path(self.role))
            acl = party_acl(cfg.deployment, self.index, self._uav_roles())
        # A send blocked on a peer that stopped reading (hung host, SIGSTOP) holds this party until
        # zenoh gives up on the link; bound that by the op timeout too (the default tuning waits
        # 30 s whatever --op-timeout says, and the party can serve nothing, not even SIGTERM, meanwhile).
        # At least 1 s, so that a short op timeout does not close links on an ordinary burst.
        tuning = zc.LinkTuning(block_wait_before_close_us=int(max(cfg.op_timeout_s, 1.0) * 1e6))
        request_link_limit = REQUEST_LINK_SLACK * self._max_request_bytes
        self._zenoh_settings = zc.party_settings(self.index, cfg.addresses, tls=tls, insecure=cfg.insecure,
                                                 bind=cfg.bind, access_control=acl, tuning=tuning,
                                                 ingress_size_limits=((self.keys.requests_to(self.index),
                                                                       request_link_limit),))
        # The native ring kernel is built (or found) now, not inside the first session (protocol.mpc.native).
        native_kernel = native.library() is not None
        self._open_network()
        self._links.start()
        log.info(_kv(event="started", role=self.role, deployment=cfg.deployment, tls=not cfg.insecure,
                     listen=cfg.bind or cfg.addresses[self.index], max_request_bytes=self._max_request_bytes,
                     ops_for_uavs=cfg.serve_ops_to_uavs, native_kernel=native_kernel))

    def _open_network(self) -> None:
        """Open the zenoh session and declare everything this party listens and publishes on."""
        import zenoh

        from protocol.net import zenoh_config as zc
        from protocol.net.zenoh_transport import PartyPresence

        self.session = zenoh.open(zc.build_config(self._zenoh_settings))
        self.presence = PartyPresence(self.session, self.config.deployment, self.role)
        put = self._events.put
        self._entities.append(self.session.declare_subscriber(
            self.keys.requests_to(self.index),
            lambda s: put(("req", str(s.key_expr), s.payload.to_bytes()))))
        self._entities.append(self.session.declare_subscriber(
            self.keys.control("*", self.index),
            lambda s: self._on_ctl_sample(str(s.key_expr), s.payload.to_bytes())))
        for j in range(3):
            if j != self.index:
                self._ctl_pubs[j] = self.session.declare_publisher(
                    self.keys.control(self.index, j), congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE)
        self.presence.add_listener(self._on_presence)
        for role in self.presence.alive():  # tokens seen before the listener was added
            self._on_presence(role, True)

    def _close_network(self) -> None:
        for entity in [*self._entities, *self._ctl_pubs.values()]:
            try:
                entity.undeclare()
            except Exception:  # session may be gone already
                pass
        self._entities, self._ctl_pubs = [], {}
        if self.presence is not None:
            self.presence.close()
        if self.session is not None:
            self.session.close()
        self.session = self.presence = None

    # -- link checks (parties.link_check) --------------------------------------------
    def _on_presence(self, role: str, alive: bool) -> None:
        """zenoh callback: a link this party connects came (back) up: echo over it.  The leader left: its orders
        for the requests pending here may be lost (handled on the main loop, `_drop_pending`)."""
        if alive and role in PARTY_ROLES and PARTY_ROLES.index(role) < self.index:
            self._links.watch(PARTY_ROLES.index(role))
        if not alive and role == PARTY_ROLES[LEADER] and self.index != LEADER:
            self._events.put(("leader_lost", "", b""))

    def _on_ctl_sample(self, key: str, payload: bytes) -> None:
        """zenoh callback: echoes are handled at once, other control messages on the main loop."""
        parts = key.split("/")
        sender = parts[3] if len(parts) == 5 else ""
        if sender in ("0", "1", "2") and int(sender) != self.index and self._links.intercept(int(sender), payload):
            return
        self._events.put(("ctl", key, payload))

    def _send_ctl(self, peer: int, payload: bytes) -> None:
        self._ctl_pubs[peer].put(payload)

    def _ctl_ready(self, peer: int) -> bool:
        return bool(self._ctl_pubs[peer].matching_status.matching)

    def _relink(self, peers: list[int]) -> None:
        """Reopen the zenoh session: a link to `peers` did not echo, so one direction of it is dead."""
        now = time.monotonic()
        if now - self._last_relink < self._relink_interval_s:
            log.warning(_kv(event="relink_deferred", peers=peers,
                            wait_s=round(self._last_relink + self._relink_interval_s - now, 1)))
            for peer in peers:  # check again later; relink then if it still does not echo
                self._links.watch(peer)
            return
        recent = now - self._last_relink < RELINK_MAX_INTERVAL_S
        self._relink_interval_s = min(2 * self._relink_interval_s, RELINK_MAX_INTERVAL_S) if recent \
            else RELINK_MIN_INTERVAL_S
        self._last_relink = now
        log.warning(_kv(event="relink", role=self.role, peers=peers,
                        reason="a link did not echo after it came up; reopening the zenoh session"))
        self._drop_pending("this party lost its link to the others (relinked); ask again")
        self._links.reset()
        self._close_network()
        for attempt in range(1, RELINK_OPEN_ATTEMPTS + 1):
            try:
                self._open_network()
                return
            except Exception as exc:  # e.g. the listen port not free again yet; the error text may hold addresses
                log.warning(_kv(event="relink_retry", attempt=attempt, error=type(exc).__name__))
                self._close_network()
                if attempt == RELINK_OPEN_ATTEMPTS:
                    raise
                time.sleep(1.0)

    def stop(self) -> None:
        """Stop serving (signal-safe): a batch in flight is given up within the transport's STOP_POLL_S (its
        peers are told by the abort frame, its clients by an error), and the requests waiting here are refused."""
        self._stop.set()
        self._events.put(("stop", "", b""))

    def _refuse_pending_on_stop(self) -> None:
        """Tell every client with a request waiting here that this party is stopping, instead of letting it wait
        for the party's liveliness token to go."""
        reason = f"{self.role} is shutting down; ask again when it is back"
        for rid, (header, _) in list(self._pending.items()):
            log.warning(_kv(event="request_rejected", client=header.client, request=rid[:16], reason=reason))
            try:
                self._send_error(header.client, rid, reason)
            except Exception:  # noqa: BLE001  best effort: the session may be going
                pass
        self._pending.clear()

    def close(self) -> None:
        if self.session is not None:
            self._refuse_pending_on_stop()
        self._links.close()
        self._close_network()
        log.info(_kv(event="stopped", role=self.role, served=self.served))

    # -- main loop ----------------------------------------------------------------
    def serve(self) -> None:
        unscheduled = 0  # events handled since the leader last scheduled
        while not self._stop.is_set():
            try:
                kind, key, payload = self._events.get(timeout=TICK_S)
            except queue.Empty:
                kind, key, payload = "tick", "", b""
            try:
                if kind == "req":
                    self._on_request(key, payload)
                elif kind == "ctl":
                    self._on_control(key, payload)
                elif kind == "leader_lost":
                    self._drop_pending("the leader (party 0) left the network; ask again")
                if self._scheduler is not None:
                    # The leader reads every report queued meanwhile (a session blocks this thread) before it
                    # picks the next batch, so the pick sees every client that is waiting (parties.schedule).
                    unscheduled += 1
                    if self._events.empty() or unscheduled >= MAX_EVENTS_BEFORE_SCHEDULING:
                        unscheduled = 0
                        self._schedule()
                elif self._to_leader:
                    self._flush_to_leader()
                failed = self._links.failed()
                if failed:
                    self._relink(failed)
            except Exception:  # a bug must not take the party down; it is logged without data
                log.exception(_kv(event="internal_error", role=self.role, kind=kind))

    # -- requests -----------------------------------------------------------------
    def _on_request(self, key: str, payload: bytes) -> None:
        parsed = self.keys.parse_request(key)
        if parsed is None:
            log.warning(_kv(event="request_rejected", reason="malformed key"))
            return
        client, request_id, _ = parsed
        try:
            # Both bounds before decoding: the key's client is authenticated (only its certificate may put there).
            if len(payload) > self._max_request_bytes:
                raise messages.MessageError(f"request of {len(payload)} bytes exceeds this party's limit of "
                                            f"{self._max_request_bytes} bytes (its largest legitimate request)")
            held = sum(1 for h, _ in self._pending.values() if h.client == client)
            if held >= self.config.max_pending_per_client:
                raise messages.MessageError(f"too many requests in flight: {held} of this client's requests are "
                                            f"pending here, at most {self.config.max_pending_per_client} allowed")
            header, inputs = messages.decode_request(payload, self.index)
            if (header.client, header.request_id, header.deployment) != (client, request_id, self.config.deployment):
                raise messages.MessageError("request key and header disagree")
            if request_id in self._seen:
                raise messages.MessageError("duplicate request id (replayed request)")
            shapes = [tuple(s.shape) for s in header.inputs]
            program = lookup(header.program, [s.name for s in header.inputs], header.params, shapes,
                             [s.frac for s in header.inputs], self.model)
            authorize(program, self._callers)
            if UAV not in program.callers:  # an engine op, served with serve_ops_to_uavs: bounded per request
                n_in, n_out = elements(program, shapes)
                if max(n_in, n_out) > self.config.max_ops_input_elements:
                    raise ProgramError(f"request of {n_in} input and {n_out} output elements exceeds this party's "
                                       f"limit of {self.config.max_ops_input_elements} for the engine's ops")
        except (FrameError, ProgramError) as exc:
            log.warning(_kv(event="request_rejected", client=client, request=request_id[:16], reason=str(exc)))
            self._send_error(client, request_id, str(exc))
            return
        self._remember(request_id)
        self._pending[request_id] = (header, inputs)
        log.info(_kv(event="request", client=client, request=request_id[:16], program=header.program,
                     shapes=[tuple(s.shape) for s in header.inputs]))
        self._tell_leader(Control(type="have", request_ids=[request_id], digest=header.public_digest()))

    def _drop_pending(self, reason: str) -> None:
        """Fail every request waiting here: the leader's run or reject orders for them may have been lost with
        the link, and a request no order reaches would wait here for ever, counted against its client's
        max_pending_per_client.  At the leader they are withdrawn from its schedule instead, so the rejection
        reaches the other parties and the clients the usual way and no batch is scheduled with them."""
        if self._scheduler is not None:
            self._scheduler.withdraw(list(self._pending), reason)
            return
        for rid, (header, _) in list(self._pending.items()):
            log.warning(_kv(event="request_rejected", client=header.client, request=rid[:16], reason=reason))
            self._send_error(header.client, rid, reason)
        self._pending.clear()
        self._to_leader.clear()

    def _remember(self, request_id: str) -> None:
        self._seen[request_id] = None
        while len(self._seen) > SEEN_REQUEST_MEMORY:
            self._seen.popitem(last=False)

    def _send_error(self, client: str, request_id: str, reason: str) -> None:
        if not (client and request_id) or "/" in client + request_id or "*" in client + request_id:
            return
        self._put(self.keys.client_key("err", client, request_id, self.index),
                  messages.encode_error(request_id, self.index, reason))

    def _put(self, key: str, payload: bytes) -> None:
        import zenoh

        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    # -- control ------------------------------------------------------------------
    def _tell_leader(self, msg: Control) -> None:
        if self.index == LEADER:
            self._on_control_msg(LEADER, msg)
        else:
            self._to_leader.append((time.monotonic(), msg))
            self._flush_to_leader()

    def _flush_to_leader(self) -> None:
        """Deliver held reports once the leader subscribes (zenoh drops a put nobody matches, e.g.
        while a restarted leader's link is not up yet); give up on a request after the arrival
        deadline, as the leader would, and tell its client."""
        pub = self._ctl_pubs[LEADER]
        if pub.matching_status.matching:
            for _, msg in self._to_leader:
                pub.put(msg.model_dump_json().encode())
            self._to_leader.clear()
            return
        now, keep = time.monotonic(), []
        for since, msg in self._to_leader:
            if now - since <= self.config.arrival_deadline_s:
                keep.append((since, msg))
                continue
            for rid in msg.request_ids:
                entry = self._pending.pop(rid, None)
                log.warning(_kv(event="request_rejected", request=rid[:16], reason="leader unreachable"))
                if entry is not None:
                    self._send_error(entry[0].client, rid, "the leader (party 0) is not reachable")
        self._to_leader = keep

    def _on_control(self, key: str, payload: bytes) -> None:
        parts = key.split("/")
        try:
            sender = int(parts[3])
            if sender not in range(3) or sender == self.index:
                raise ValueError
            msg = Control.model_validate_json(payload)
        except (ValueError, IndexError, ValidationError):
            log.warning(_kv(event="control_rejected", reason="malformed control message"))
            return
        self._on_control_msg(sender, msg)

    def _on_control_msg(self, sender: int, msg: Control) -> None:
        if msg.type == "have":
            if self._scheduler is None or msg.digest is None:
                return
            for rid in msg.request_ids:
                own = self._pending.get(rid) if sender == self.index else None
                self._scheduler.note(sender, rid, msg.digest, client=own[0].client if own is not None else None)
        elif msg.type == "run":
            if sender != LEADER or msg.session_id is None:
                log.warning(_kv(event="control_rejected", reason="run order not from the leader"))
                return
            age = time.time() - msg.issued_at if msg.issued_at is not None else 0.0
            if age > self.config.op_timeout_s:
                # The peers gave up on this session long ago (e.g. this party was suspended):
                # joining it would only stall the requests queued behind it.
                log.warning(_kv(event="batch_skipped", session=msg.session_id[:16], age_s=round(age, 1)))
                for rid in msg.request_ids:
                    entry = self._pending.pop(rid, None)
                    if entry is not None:
                        self._send_error(entry[0].client, rid, "secure computation failed: the order to run "
                                         "it reached this party too late")
                return
            self._run_batch(bytes.fromhex(msg.session_id), msg.request_ids)
        elif msg.type == "reject" and sender == LEADER:
            for rid in msg.request_ids:
                entry = self._pending.pop(rid, None)
                if entry is not None:
                    self._send_error(entry[0].client, rid, msg.reason or "rejected by the leader")

    def _schedule(self) -> None:
        sched = self._scheduler
        sched.expire()
        for rid, reason in sched.take_rejections():
            entry = self._pending.pop(rid, None)
            log.warning(_kv(event="request_rejected", request=rid[:16], reason=reason))
            for pub in self._ctl_pubs.values():
                pub.put(Control(type="reject", request_ids=[rid], reason=reason).model_dump_json().encode())
            if entry is not None:
                self._send_error(entry[0].client, rid, reason)
        batch = sched.next_batch()
        if batch:
            session_id = new_session_id()
            order = Control(type="run", request_ids=batch, session_id=session_id.hex(),
                            issued_at=time.time()).model_dump_json().encode()
            for pub in self._ctl_pubs.values():
                pub.put(order)
            self._run_batch(session_id, batch)
            sched.batch_finished()

    # -- secure computation ----------------------------------------------------------
    def _run_batch(self, session_id: bytes, request_ids: list[str]) -> None:
        from protocol.net.zenoh_transport import run_party

        entries = [self._pending.pop(rid, None) for rid in request_ids]
        started = time.perf_counter()
        try:
            if any(e is None for e in entries):
                raise ProtocolError("scheduled a request this party does not hold")
            outputs, stats = run_party(self.session, self.config.deployment, session_id, self.index, _batch_program,
                                entries, self.model, presence=self.presence, timeout_s=self.config.op_timeout_s,
                                ready_timeout_s=self.config.op_timeout_s, stop=self._stop,
                                parameters=self.model.parameters() if self.model is not None else "")
        except Exception as exc:  # noqa: BLE001  every failure of the batch is reported to its clients
            # Engine errors never carry share values; anything else (a bug, an input the checks
            # missed) is reported by type only, since its message is not known to be free of data.
            reason = str(exc) if isinstance(exc, ProtocolError) else f"internal error ({type(exc).__name__})"
            log.error(_kv(event="batch_failed", session=session_id.hex()[:16], requests=len(request_ids),
                          reason=reason))
            for rid, entry in zip(request_ids, entries, strict=True):
                if entry is not None:
                    self._send_error(entry[0].client, rid, f"secure computation failed: {reason}")
            return
        for rid, (header, _), outs in zip(request_ids, entries, outputs, strict=True):
            self._put(self.keys.client_key("res", header.client, rid, self.index),
                      messages.encode_result(bytes.fromhex(rid), self.index, outs))
            self.served += 1
        log.info(_kv(event="batch_done", session=session_id.hex()[:16], requests=len(request_ids),
                     ms=round((time.perf_counter() - started) * 1e3, 2), ids=",".join(r[:16] for r in request_ids),
                     stats=json.dumps(stats, separators=(",", ":"))))


def _batch_program(ctx, entries, model):
    """Runs at every party: the scheduled requests in one MPC session.

    Generate requests with the same public parameters run as one batched forward
    (prompts left-padded, see parties.generation.run_batched), so every round is
    shared by the swarm; other programs run one after another.
    """
    shares_per_request = []
    for header, inputs in entries:
        request_id = bytes.fromhex(header.request_id)
        with ctx.label("input"):  # boolean inputs (a prompt's bit-packed one-hot) cost one B2A here
            shares_per_request.append({
                spec.name: io.receive_client_input(ctx, inp, tuple(spec.shape), idx, nonce_id=request_id)
                for idx, (spec, inp) in enumerate(zip(header.inputs, inputs, strict=True))
            })
    outputs: list[dict | None] = [None] * len(entries)
    groups: dict[tuple[str, str], list[int]] = {}
    for k, (header, _) in enumerate(entries):
        if REGISTRY[header.program].batched is not None:
            groups.setdefault((header.program, json.dumps(header.params, sort_keys=True)), []).append(k)
    for (name, _), members in groups.items():
        with ctx.label(name):
            outs = REGISTRY[name].batched(ctx, model, [shares_per_request[k] for k in members],
                                          entries[members[0]][0].params)
        for k, out in zip(members, outs, strict=True):
            outputs[k] = out
    for k, (header, _) in enumerate(entries):
        if outputs[k] is None:
            with ctx.label(header.program):
                outputs[k] = REGISTRY[header.program].fn(shares_per_request[k], header.params)
    results = [[(name, io.output_for_client(y), y.frac) for name, y in outs.items()] for outs in outputs]
    return results, _public_stats(ctx)


def _public_stats(ctx) -> dict:
    """This party's public cost of a session: rounds, bytes and wall ms per phase, bytes per peer.

    Counts and times only (the same figures the benchmarks print), for the `batch_done` log line
    from which the demo's report attributes MPC cost to each UAV request.
    """
    m = ctx.meter
    return {"rounds": m.total.rounds, "bytes": m.total.bytes_sent, "bytes_to": dict(m.bytes_to),
            "phases": m.phase_summary(2)}


def serve_forever(config: DaemonConfig) -> None:
    """Run a daemon in the foreground; SIGTERM and SIGINT stop it cleanly."""
    import signal

    daemon = PartyDaemon(config)
    daemon.start()

    def _handle(signum, frame):  # noqa: ARG001
        log.info(_kv(event="signal", signal=signal.Signals(signum).name))
        daemon.stop()

    signal.signal(signal.SIGTERM, _handle)
    signal.signal(signal.SIGINT, _handle)
    try:
        daemon.serve()
    finally:
        daemon.close()
