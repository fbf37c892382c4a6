"""facemorph studio: the Open3D visualizer app (a thin front end over facemorph.studio)."""
