"""Training and evaluation of the learned occupancy (``magician-train-occupancy``, issue 11).

It drives in-process sessions of the planner core (``magician.service``) through simulated
episodes on the procedural scenes (``magician.simulator``), snapshots the proxies' state, labels
it with the generators' exact inside tests, and trains the U-Net that ``magician.service.occupancy``
serves. Nothing in the service or the simulator imports this package.
"""
