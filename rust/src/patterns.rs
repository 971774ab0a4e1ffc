//! Gearing patterns (which entries of the structure matrix may be non-zero): enumeration and ids.
