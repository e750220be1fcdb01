"""Pure geometry helpers (SE2 transforms, angles, boxes); numpy, vectorized over leading axes."""
