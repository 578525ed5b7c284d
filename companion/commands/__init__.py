"""Sub-commands of the ``companion`` CLI; each module has ``register(subparsers)``."""
