//! The `mbmpc` binary: thin; parses the command line and calls the library.
fn main() {
    println!("mbmpc");
}
