//! One design for many postures (to come).
