# A convex polygon robot given by its vertices (robot frame, metres; either orientation).
vertices:
  - [-0.6, -0.4]
  - [0.5, -0.4]
  - [0.8, 0.0]
  - [0.5, 0.4]
  - [-0.6, 0.4]
length: null
width: null
