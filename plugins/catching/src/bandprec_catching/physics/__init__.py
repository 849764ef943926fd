"""Physics checks of a plan: contact settings, the bat driver, MuJoCo and Drake, the contact envelope."""
