"""The synthetic tabletop scenes: scene, ray caster and source."""
