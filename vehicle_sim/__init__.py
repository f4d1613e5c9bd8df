"""One simulated quadcopter (or a batch): parameters, dynamics, controller, rotors, sensors."""
