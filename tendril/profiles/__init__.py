"""Named profiles: each a TOML file of dotted config keys, applied as `--set` items would
be, under the command line's own (`python launch.py --profile NAME`, a protocol's
`profile = "NAME"`)."""
