"""Sub-commands of the forestgen CLI, one module each (see forestgen.cli)."""
