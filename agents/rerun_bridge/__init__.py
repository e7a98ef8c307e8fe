"""The Rerun bridge: the whole network of an arm, live, in Rerun (docs/protocol.md, Agents);
docs/rerun.md says what it logs, where, and how it stays out of the control loop's way.

Its modules: `entities` (the paths and names logged), `recorder` (a handler per key),
`columns` (the 3D shapes, and rows sent as columns), `network` (the graph), `blueprint`
(the default layout), `viewer` (the file and the viewers), `__main__` (the agent)."""


from agents.rerun_bridge.entities import *  # noqa: F403  (`rerun_bridge.TICK`, ...)


def __getattr__(name: str) -> object:
    """`rerun_bridge.Recorder`, imported when asked for: the Rerun SDK takes 0.8 s to import,
    which the bridge spends after it is live (`RerunBridge.drain`), not before tick 0."""
    if name == "Recorder":
        from agents.rerun_bridge.recorder import Recorder

        return Recorder
    raise AttributeError(name)
