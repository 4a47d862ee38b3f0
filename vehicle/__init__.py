"""Vehicle runtime (runs on each car): drivers, UKF belief, Zenoh peers, ONNX policy, safety. No torch."""
