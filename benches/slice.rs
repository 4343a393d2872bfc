fn main() {
    println!("bench slice: not implemented yet");
}
