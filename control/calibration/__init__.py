"""Joint-free self-calibration of parallel robots (paper 000 §4, §5.2): identify the joint centres from
camera-measured poses at known leg conditions (joint limits), without reading any joint value."""
