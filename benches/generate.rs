fn main() {
    println!("bench generate: not implemented yet");
}
