"""Static files of the operator screen (served by cell.control)."""
