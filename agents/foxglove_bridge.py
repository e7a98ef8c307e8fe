"""The Foxglove bridge: the arm's network live in Foxglove or Lichtblick (docs/protocol.md,
Agents), on the Foxglove SDK's WebSocket server (subprotocol `foxglove.sdk.v1`), and
recorded to `<run dir>/foxglove.mcap`. Opt-in: `launch.py --foxglove`."""

from __future__ import annotations

import argparse
import threading
from collections import deque
from pathlib import Path
from typing import Any, ClassVar

import foxglove
import msgspec
from foxglove import Capability, Parameter

from tendril import config, keys, scene
from tendril.agent import Agent, every
from tendril.cli.agents import list_agents
from tendril.messages import BadPayload, Estop, Message, ParamChanged, ParamSet, decode
from tendril.scene import Scene
from tendril.tap import Tap

FLUSH_S = 0.1
"""How often the main thread takes what has come: the scene is drawn as often. As the Rerun
bridge it stays out of the loop's way: Zenoh keeps what comes in a ring, and what a client
sends waits for that round too."""
QUEUE_MAX = 20_000
"""Messages that may wait for the main thread; when more come, Zenoh lets the oldest go."""
DEFAULT_PORT = 8765
"""The Foxglove WebSocket protocol's usual port."""
RECORDING = "foxglove.mcap"
"""In the run folder: everything served, the scene too, as MCAP (the SDK's writer), a
recording that Foxglove and Lichtblick open with the arm in 3D."""


def schema_of(message: type[Message]) -> dict[str, Any]:
    """The JSON schema of `message`'s JSON (msgspec's), its object at the top, as Foxglove
    takes it (msgspec puts a reference there)."""
    found = msgspec.json.schema(message)
    defs = found["$defs"]
    return {**defs[found["$ref"].rsplit("/", 1)[-1]], "$defs": defs}


class FoxgloveBridge(Agent):
    """Serve the arm's whole network to Foxglove: channels, the 3D scene, parameters, estop."""

    publishes = (keys.ESTOP, keys.PARAM_SET)
    recording = None

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--host", default="127.0.0.1",
                            help="where the server listens: 127.0.0.1 this machine only, "
                            "0.0.0.0 other machines too (default: %(default)s)")
        parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                            help="the server's port (default: %(default)s)")

    def setup(self) -> None:
        self.tap = Tap(self.session, self.arm, QUEUE_MAX, self.cfg.network.max_payload_bytes)
        self.asked: deque[ParamSet | tuple[str | None, bytes]] = deque()
        """What clients sent, for the main thread: parameters set, and (topic, data) of a
        message on a client channel."""
        self.values: dict[str, Any] = {}
        """The tunable keys' values as the agents last said (`param/changed`)."""
        self.scene = Scene(self.cfg)
        self.lock = threading.Lock()
        path = Path(self.args.run_dir) / RECORDING
        path.parent.mkdir(parents=True, exist_ok=True)
        self.recording = foxglove.open_mcap(path, allow_overwrite=True)
        self.served = _Served.on(self.args.host, self.args.port, self.arm)
        self.served.listener.bridge = self
        self.log.info("Foxglove: open ws://%s:%d in Foxglove or Lichtblick (Open connection, "
                      "Foxglove WebSocket)", self.args.host, self.served.server.port)

    def teardown(self) -> None:
        self.drain()  # what came since the last round: the episode's result, say
        if self.recording is not None:
            self.recording.close()

    # what clients ask, on the server's threads: kept for the main thread

    def parameters(self) -> list[Parameter]:
        """The live agents' tunable keys with their values (a key this config has not, of
        another version's agent, left out): the server's parameters. One set from a client
        goes out as `param/set`, which the agent that takes it answers (`param/changed`)
        and logs."""
        tunable = sorted({k for a in list_agents(self.session, self.arm) for k in a.tunable})
        found = []
        with self.lock:
            for k in tunable:
                try:
                    value = self.values.get(k, _plain(config.value_of(self.cfg, k)))
                except config.ConfigError:
                    continue
                found.append(Parameter(k, value=value))
        return found

    def ask(self, what: ParamSet | tuple[str | None, bytes]) -> None:
        with self.lock:
            self.asked.append(what)

    # the main thread

    @every(FLUSH_S)
    def drain(self) -> None:
        """A round: what clients sent, what came on the arm's keys, and `scene`, the arm in
        3D (tendril.scene: the backbone, the targets, the sensors' rays) drawn anew, with
        `tf`, its frame `base` in `world`."""
        with self.lock:
            asked, self.asked = list(self.asked), deque()
        for what in asked:
            if isinstance(what, ParamSet):
                self.publish(keys.PARAM_SET, what)
            else:
                self.client_message(*what)
        for key, sample in self.tap.round(self.drop):
            self.deliver(key, sample.payload.to_bytes())
        if (update := self.scene.update()) is not None:
            self.served.scene.log(update)
            self.served.transforms.log(scene.BASE)

    def client_message(self, topic: str | None, data: bytes) -> None:
        """A client's message: an Estop as JSON on `estop`, the one channel a client may
        publish to, goes on the arm's; anything else is dropped and counted."""
        if topic != keys.ESTOP.expr:
            self.drop(f"client/{topic}", "a client's message on a channel that takes none "
                      f"(only {keys.ESTOP.expr} does)")
            return
        try:
            self.publish(keys.ESTOP, msgspec.json.decode(data, type=Estop))
        except (msgspec.ValidationError, msgspec.DecodeError) as e:
            self.drop(keys.ESTOP.expr, f"a client's estop that is not an Estop: {e}")

    def deliver(self, key: str, payload: bytes) -> None:
        """A message of the arm to its channel; a payload that does not decode is dropped
        and counted, as in every agent."""
        found = keys.for_key(key)
        if found is None or found.queryable:
            return
        try:
            msg = decode(found.message, payload)
        except BadPayload as e:
            self.drop(key, str(e))
            return
        self.scene.take(key, msg)
        if isinstance(msg, ParamChanged) and not msg.refused:
            with self.lock:
                self.values[msg.key] = _plain(config.parse_value(msg.value))
        self.served.channel(key, found.message).log(msgspec.json.encode(msg))


def _plain(value: Any) -> Any:
    """A config value as a Foxglove parameter takes it: a list for a tuple."""
    return list(value) if isinstance(value, tuple) else value


class _Served:
    """The server and its channels: one per process and port, kept from episode to episode
    (each episode's bridge takes it over), so that a client stays connected across
    `--episodes`; stopped when the process ends."""

    served: ClassVar[dict[tuple[str, int], _Served]] = {}

    def __init__(self, host: str, port: int, arm: str) -> None:
        self.listener = _Listener()
        self.channels = {key.expr: foxglove.Channel(key.expr, schema=schema_of(key.message))
                         for key in keys.ALL if not key.queryable and "*" not in key.expr}
        self.scene = foxglove.channels.SceneUpdateChannel(scene.TOPIC)
        self.transforms = foxglove.channels.FrameTransformChannel(scene.TRANSFORMS)
        self.server = foxglove.start_server(
            name=f"tendril {arm}", host=host, port=port, server_listener=self.listener,
            capabilities=[Capability.Parameters, Capability.ClientPublish],
            supported_encodings=["json"])

    @classmethod
    def on(cls, host: str, port: int, arm: str) -> _Served:
        if (host, port) not in cls.served:
            cls.served[(host, port)] = cls(host, port, arm)
        return cls.served[(host, port)]

    def channel(self, key: str, message: type[Message]) -> foxglove.Channel:
        """The channel of the concrete relative `key`, JSON messages with its message's JSON
        schema: the protocol's keys' from the start, a wildcard's (`pull/<behaviour>`,
        `log/<agent>`) made when first heard."""
        if key not in self.channels:
            self.channels[key] = foxglove.Channel(key, schema=schema_of(message))
        return self.channels[key]


class _Listener(foxglove.ServerListener):
    """The server's callbacks, on its threads, handed to the episode's bridge (none between
    episodes: a client's request then is let go)."""

    def __init__(self) -> None:
        self.bridge: FoxgloveBridge | None = None
        self.client_topics: dict[int, str] = {}

    def on_get_parameters(self, client, param_names, request_id=None) -> list[Parameter]:
        found = self.bridge.parameters() if self.bridge else []
        return [p for p in found if not param_names or p.name in param_names]

    def on_set_parameters(self, client, parameters, request_id=None) -> list[Parameter]:
        for p in parameters:
            if self.bridge:
                self.bridge.ask(ParamSet(key=p.name,
                                         value=config.toml_value(_plain(p.get_value()))))
        return parameters

    def on_client_advertise(self, client, channel) -> None:
        self.client_topics[channel.id] = channel.topic

    def on_client_unadvertise(self, client, client_channel_id) -> None:
        self.client_topics.pop(client_channel_id, None)

    def on_message_data(self, client, client_channel_id, data) -> None:
        if self.bridge:
            self.bridge.ask((self.client_topics.get(client_channel_id), bytes(data)))


if __name__ == "__main__":
    FoxgloveBridge.main()
