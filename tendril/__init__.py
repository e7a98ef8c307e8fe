"""tendril: a plant-inspired behaviour-based reaching controller for continuum arms."""
