"""formation-mpc core: scenario, model, cost, metrics, messages and their codec, the fault model, the plant. No processes, transports, terminals or viewers."""
