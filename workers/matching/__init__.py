"""The pairwise matcher: the "disparity maps" ``D_ij`` the fusion takes as input (thesis section 3.1).

Pure kernels, arrays in, arrays out, no I/O; ``service/match.py`` reads the
scene, runs them per pair and writes the matches.

* :mod:`.pairs` -- which camera pairs to match, from the camera poses;
* :mod:`.silhouette` -- object silhouettes and dark-backdrop masks (the
  Middlebury recipe), and the silhouette consistency of a mesh;
* :mod:`.stereo` -- dense two-view stereo of one pair: rectification, SGBM
  disparity, left-right check, speckle filter, matches in original pixels.
"""
