"""Command-line programs of the `hrm` tool: everything a user runs."""
