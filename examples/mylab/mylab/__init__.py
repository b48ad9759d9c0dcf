"""A research group's own controllers for qbjax, kept outside qbjax itself."""
