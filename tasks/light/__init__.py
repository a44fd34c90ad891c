"""Surface albedo and dynamic scene illumination from the animated body (thesis ch. 5)."""
