mesh:
  factor: 1
