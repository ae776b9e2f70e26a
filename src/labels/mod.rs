//! Ground-truth tag rules (in progress).
