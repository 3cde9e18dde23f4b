"""Models from elsewhere and the harness that compares them: peers, peer specs, weight imports (pretrained), ONNX
export, robustness. May import everything below tools."""
