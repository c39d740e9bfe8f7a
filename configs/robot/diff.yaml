# Default differential-drive robot: 1.6 m (along the heading) x 2.0 m rectangle centred at the origin.
vertices: null
length: 1.6
width: 2.0
