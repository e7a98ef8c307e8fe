"""The paper's experiments, as declared protocols run over many trials (docs/experiments.md):
an experiment's TOML file, a runner that hands its trials out over Zenoh, workers that run
them as whole `launch.py --sim` episodes, and the statistics beside the paper's Table I.

    python -m sim.experiments run docs/protocols/paper.toml --workers 2"""
