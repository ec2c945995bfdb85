"""RPCIN position-encoding study: model, probe, training and evaluation for the SimB scenes."""
