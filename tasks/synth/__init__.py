"""Ground-truth synthetic sequences: a shaped, clothed, animated body in a lit room."""
