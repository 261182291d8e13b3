"""NGS-side operations: acquisition of the guide stars, the sky they are seen on."""
