"""pymavlink bindings generated from ``mavwire/dialect/mqs.xml``; do not edit (regenerate)."""
