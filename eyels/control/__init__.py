"""Controllers: ``decide(observation, memory) -> (command, memory)``, built by name (:mod:`eyels.control.registry`).

They see the perception's Observation (pixels), the joint readings and the hand marks: nothing of the simulator.
"""
