//! Neural network models.
