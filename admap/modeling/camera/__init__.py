"""Camera branch: ResNet + FPN, the camera-aware DepthNet and the LSS view transform."""
