"""PyTorch reference of the SG-WAM parts without an upstream implementation
(resamplers, fusion, guidance branch, action expert, sampler). Contract: docs/sgwam_heads.md."""
