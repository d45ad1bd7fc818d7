"""World models: modules with TD-MPC2's verbs (encode, next, reward, Q, pi)."""
