"""The package version, in a module of its own so that any submodule can read it without importing the
package root (whose ``register()`` imports the policies, which would make a cycle)."""

__version__ = "0.1.0"
