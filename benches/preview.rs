fn main() {
    println!("bench preview: not implemented yet");
}
