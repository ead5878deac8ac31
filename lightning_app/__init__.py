"""The oasis-dc application layer: command-line entry points (and, later, the Lightning modules and configs)."""
