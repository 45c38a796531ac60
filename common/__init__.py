"""What every package of the testbed uses and no role owns: the typed configuration (``common.config``)
and the state layout (``common.state``)."""
