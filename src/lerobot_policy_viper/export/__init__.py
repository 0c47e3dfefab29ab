"""Export of a trained Viper checkpoint to ONNX (`viper-export`) and the ONNX Runtime backend that
`--policy.runtime=onnx` runs at inference.

Two graphs per checkpoint, the split the PyTorch policy already has at inference: `encoder.onnx`
turns one observation's camera frames into their per-frame features (the cache entry of that step;
camera inputs only) and `planner.onnx` computes one plan from the histories, i.e. the proprio
window and the cached features of the history frames (or the environment-state window), given as
explicit inputs. The policy's history bookkeeping (`StepHistory`, mu, temporal ensembling, the
monitor) stays in `ViperPolicy`, unchanged; normalisation stays in LeRobot's processors, whose
files the exported folder keeps. Needs the `export` extra (`onnx`, `onnxscript`, `onnxruntime`),
imported only here.
"""
