"""Runtimes: the in-process one, and the processes of the distributed one (Zenoh transport, node, agent, plant and logger processes, launcher); the command line."""
