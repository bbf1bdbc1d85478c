"""The paper's evaluation over (task, policy): CT on probes, recall, generalisation,
fidelity and neural probes, assembled by `python -m eval report`."""
