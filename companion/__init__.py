"""companion: onboard software that docks a drone 1.0 m above a splicing sleeve.

Importing this package has no side effects: nothing is downloaded, nothing is configured.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
