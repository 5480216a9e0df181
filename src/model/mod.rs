//! The learned dynamics model: MLP, normalisation, Adam training, model file. (Placeholder.)
