"""The synthetic tabletop scenes: scene and scripted motion, textures, ray caster, renderer and source."""
