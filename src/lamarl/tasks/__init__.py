"""Tasks built on the physics core; each implements the contract of :mod:`lamarl.tasks.base`."""
