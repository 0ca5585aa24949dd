"""System identification of the plant and the bumper sensor (issue 15)."""
