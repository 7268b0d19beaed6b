"""One definition of the arm's physics: the energy terms as Warp functions and the
device table of per-joint coefficients every solver reads (docs/model.md)."""
