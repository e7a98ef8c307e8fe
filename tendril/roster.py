"""The agents known by name: the paper's behaviours, the agents of each mode, and the
module each runs as `python -m MODULE` (docs/protocol.md, Launch)."""

BEHAVIOURS = ("circumnutation", "bend", "resist", "knowledge", "reach", "arbiter")
MODES = {
    "sim": ("sim", *BEHAVIOURS, "rerun_bridge"),
    "hardware": ("dynamixel", "proximity", *BEHAVIOURS, "rerun_bridge"),
    "emulate": ("twin", "dynamixel", "proximity", *BEHAVIOURS, "rerun_bridge"),
}
"""The agents of each mode; `emulate` is `--hardware --emulate`, the dry run."""
MODULES = {
    "sim": "sim",
    "twin": "sim.twin",
    "dynamixel": "drivers.dynamixel",
    "proximity": "drivers.proximity",
    "rerun_bridge": "agents.rerun_bridge",
    "foxglove_bridge": "agents.foxglove_bridge",
    **{name: f"agents.{name}" for name in BEHAVIOURS},
}
