"""What every package of the testbed uses and no role owns: the typed configuration (``common.config``),
the state layout (``common.state``) and the stack dump on SIGUSR1 (``common.stacks``)."""
