"""The paper's mathematics: formation, measurement graph, network model, Kalman filter."""
