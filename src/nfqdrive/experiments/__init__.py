"""The paper's experiments (fig. 4, section III, fig. 9, section IV) as functions."""
