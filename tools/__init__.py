"""Developer tools run from a checkout (`python -m tools.NAME`), imported by the tests like any
module; not shipped in the wheel (they read the source tree, not the installed package)."""
