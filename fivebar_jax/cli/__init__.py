"""The ``fivebar`` command line: ``main`` maps names to one module per command."""
