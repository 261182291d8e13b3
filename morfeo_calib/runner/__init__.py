"""Embedded closed-loop reference runner and the validation gate."""
